"""Timings: how fast, how much memory, how many messages (`python -m benchmarks.NAME` from the
repository root), each printing its figures with the machine. Studies, whose outcome is a result
rather than a speed, live in `experiments/` (docs/design.md, Code map)."""
