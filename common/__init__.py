"""What every qroute role shares: problems, the policy, quantum heads, config, wire formats."""
