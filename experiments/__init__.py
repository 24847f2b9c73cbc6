"""Experiments over seeds: variants of a configuration trained in worker processes on one common
validation set, resumable and in parallel, and the report that decides between them (the
command lines are launch/compare_heads.py and launch/haul_study.py)."""
