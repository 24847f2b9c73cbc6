"""Supervising a run's processes: children with restarts and backoff, the distributed run's
watch loop, progress lines, and what a gateway batch costs (launch/local.py is its command line)."""
