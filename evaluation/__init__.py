"""Routing instances with a trained policy: reading instance files and suites, solving them, the
`.sol` files and the summaries (launch/eval.py is its command line)."""
