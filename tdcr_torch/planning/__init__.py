"""Planning: load a trained model from a checkpoint and execute its plan on the robot."""

from .plan import Plan, Planner, load_planner

__all__ = ["Plan", "Planner", "load_planner"]
