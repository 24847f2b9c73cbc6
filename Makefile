# Two commands on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test setup lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, exactly pinned, so that nothing pulls a CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,japan]'
	-$(BIN)/rerun analytics disable >/dev/null 2>&1
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/python -m launch.local --actors 2 --preset paper --epochs 3 --batches 20 --batch-size 128

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy common learner actors qpu_gateway launch evaluation supervision experiments

bench: $(STAMP)
	$(BIN)/python -m benchmarks.train_throughput

clean:
	rm -rf $(VENV) runs
