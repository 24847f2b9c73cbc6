"""Timings and experiments as scripts: `python -m benchmarks.NAME` from the repository root
(docs/design.md, Code map)."""
