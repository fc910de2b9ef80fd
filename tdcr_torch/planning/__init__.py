"""Planning: load a trained model from a checkpoint and execute its plan on the robot."""

from .plan import Plan, Planner, execute_waypoints, load_planner

__all__ = ["Plan", "Planner", "execute_waypoints", "load_planner"]
