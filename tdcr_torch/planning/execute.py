"""Executing a plan on the robot: waypoints -> sequential, warm-started IK -> executed tips.

The paper's way: the first waypoint by a cold-start solve with restarts (or from the rest
configuration, as the authors' scripts do), each next one warm-started from the previous
solution (:func:`tdcr_torch.robot.ik.solve_ik_trajectory`). Used by the planner
(:mod:`tdcr_torch.planning.plan`), the evaluation (:func:`tdcr_torch.evaluation.metrics.execute_from_rest`)
and the executed-curve metrics of the training loop.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..robot import TendonRobot
from ..robot.ik import solve_ik, solve_ik_trajectory

__all__ = ["execute_waypoints"]


def execute_waypoints(robot: TendonRobot, waypoints: Tensor, first_restarts: int = 8, restarts: int = 2,
                      tol: float = 1e-5, from_rest: bool = False):
    """Execute planned waypoints ``(B, M, 3)``: the first by a cold-start IK (with
    ``first_restarts`` random restarts; ``from_rest``: a solve from the rest configuration
    ``q = 0``, insertion at its default, as the authors' scripts do), each following one
    warm-started from the previous solution, each to the position tolerance ``tol`` (m). Returns
    ``q (B, M, n_q)``, executed ``tip (B, M, 3)`` and ``error (B, M)`` (m)."""
    # leave any inference mode / no_grad of the caller (solve_ik(jacobian="autograd") needs a graph)
    with torch.inference_mode(False), torch.enable_grad():
        W = waypoints.detach().clone().to(dtype=robot.dtype, device=robot.device)
        first = solve_ik(robot, W[:, 0], robot.home((W.shape[0],)) if from_rest else None, restarts=first_restarts,
                         tol=tol)
        rest = solve_ik_trajectory(robot, W[:, 1:], first.q, restarts=restarts, tol=tol)
        q = torch.cat((first.q[:, None], rest.q), 1)
        tip = torch.cat((first.tip[:, None], rest.tip), 1)
        err = torch.cat((first.error[:, None], rest.error), 1)
    return q, tip, err
