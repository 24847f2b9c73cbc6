# Two commands on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test setup lint bench chaos clean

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

# three minutes of faults on a routed run (a learner kill after its first checkpoint, a full disk,
# then faults drawn at random), then the same run undisturbed; fails if a batch, a process or a
# temp file is left over (benchmarks/chaos.py)
chaos: $(STAMP)
	$(BIN)/python -m benchmarks.chaos --minutes 3 --every 20 --seed 1 --epochs 16 --batches 40 \
		--script partition:a0,kill:learner,disk:learner

clean:
	rm -rf $(VENV) runs
