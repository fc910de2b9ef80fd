"""tdcr_torch: a differentiable planner that learns context-dependent tasks from demonstration
for tendon-driven continuum robots (Huang, Bentley, Hermans, Kuntz; arXiv 2110.07789)."""

from .robot import FKResult, RobotSpec, TendonRobot, load_robot

__version__ = "0.1.0"
__all__ = ["RobotSpec", "TendonRobot", "FKResult", "load_robot", "__version__"]
