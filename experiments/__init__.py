"""Studies: experiments whose outcome is a result (a verdict, a cost, a gap), each a module with its
`main` (`python -m experiments.NAME`), on one shared harness (`harness.py`: variants over seeds in
worker processes, resumable; `report.py`: intervals, tests, verdict, plots). Timings live in
`benchmarks/` instead (docs/design.md, Code map)."""
