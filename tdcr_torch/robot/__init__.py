"""Robot models: specification, forward kinematics (two integration paths) and inverse kinematics."""

from .robot import FKResult, TendonRobot
from .spec import Backbone, RobotSpec, Tendon, load_robot, load_robot_toml, load_robot_yaml, robot_from_dict

__all__ = ["Backbone", "Tendon", "RobotSpec", "load_robot", "load_robot_yaml", "load_robot_toml",
           "robot_from_dict", "TendonRobot", "FKResult"]
