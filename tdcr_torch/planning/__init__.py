"""Planning: load a trained model from a checkpoint and execute its plan on the robot."""

from .execute import execute_waypoints
from .plan import Plan, Planner, load_planner

__all__ = ["Plan", "Planner", "execute_waypoints", "load_planner"]
