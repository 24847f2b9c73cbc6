"""Vehicle routing problems: the batched env, instance sources, validation and VRPLIB I/O."""

from common.vrp.env import Instances, Trajectory, VRPState, feasible_mask, replay, tour_length
from common.vrp.generate import generate, stream_seed
from common.vrp.solution import actions_to_routes, check_solution, routes_to_actions

__all__ = [
    "Instances",
    "Trajectory",
    "VRPState",
    "actions_to_routes",
    "check_solution",
    "feasible_mask",
    "generate",
    "replay",
    "routes_to_actions",
    "stream_seed",
    "tour_length",
]
