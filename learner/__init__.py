"""The learner: REINFORCE updates with a rollout baseline, checkpoints, weight publication."""
