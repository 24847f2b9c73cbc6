"""Entry points that compose the roles: local runs, evaluation, experiments."""
