"""tdcr_torch: a differentiable planner that learns context-dependent tasks from demonstration
for tendon-driven continuum robots (Huang, Bentley, Hermans, Kuntz; arXiv 2110.07789)."""

import os as _os

# OpenMP workers that sleep at once after a parallel region instead of spinning: on a shared
# machine a spinning worker competes with whatever holds the other core (measured with
# scripts/bench_busy.py: FK of 4096 with the other core busy 1.73x -> 1.32x alone, 200 single IK
# solves 1.34x -> 1.05x; alone no slower). It takes effect only if this module is imported before
# torch loads its OpenMP runtime (the `tdcr` command, or `import tdcr_torch` first); a value
# already set is kept.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .robot import FKResult, RobotSpec, TendonRobot, load_robot  # noqa: E402

__version__ = "0.1.0"
__all__ = ["RobotSpec", "TendonRobot", "FKResult", "load_robot", "__version__"]
