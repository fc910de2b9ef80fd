"""The paper's metrics, computed as the authors' scripts compute them
(Kuntz-Lab/Tendon_Robot_Learning, ``python/src/ISMR_submission_scripts/``), and this project's
secondary ones.

* **Execution** (:func:`execute_from_rest`): the M predicted waypoints solved by IK in order,
  the first from rest (``q = 0``, insertion at its default), each next warm-started from the
  last solution; the executed tips are FK of those configurations (the scripts' ``previous_configuration
  = [0, 0, 0, 0, 0]``, then ``interactive_control`` and ``generate_tip`` per waypoint).
* **Eight** (Table I, Fig. 3; ``pure_*_eight_trajectory_r.py``): the reference displacement
  ``d̄ (M, 3)`` is the mean over the *training* demonstrations of ``K_i − K_i,0``, ``K_i`` the M
  arc-length keyframes of a demonstration mapped to the task's reference frame
  (:meth:`~tdcr_torch.tasks.base.Task.to_reference`: ``/ (40 w, 1, 40 h)`` about the start); a
  test context scores the discrete Fréchet distance between ``E − E_0`` and ``d̄``, ``E`` the M
  executed tips mapped the same way (:func:`eight_scores`). The human band is the same score of
  each training demonstration's keyframes (the scripts' ``num_df``), and here also of the
  held-out ones.
* **Double sphere, anatomy** (Fig. 5; ``double_pure_test.py``, ``ana_pure_test.py``): the discrete
  Fréchet distance between the M executed tips and the held-out demonstration's M keyframes for
  the same context (:func:`keyframe_scores`); the *oracle floor* is the score of the ideal
  curve's M keyframes for that context.
* **Dense executed curve** (this project's, :func:`dense_execution`): the configurations
  interpolated linearly between consecutive waypoints (``β`` along the shorter way round), FK
  at 20 points per segment; its Fréchet distance to the ideal curve and how far it leaves the
  task's surface.

All distances in metres.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..robot import TendonRobot
from ..robot.ik import execute_waypoints
from ..tasks.base import Task, resample_polyline
from .frechet import frechet

__all__ = ["execute_from_rest", "reference_displacement", "eight_scores", "keyframe_scores", "oracle_keyframes",
           "dense_execution"]


def execute_from_rest(robot: TendonRobot, waypoints: Tensor, tol: float = 1e-5, restarts: int = 4):
    """The authors' execution of waypoints ``(B, M, 3)``: the first IK from the rest
    configuration, each next warm-started from the previous solution, with ``restarts`` random
    restarts where a solve misses ``tol`` (0: a single local solve, which from rest stalls at the
    zero-tension bound for about half the eights; the planner uses 8 for the first waypoint and 2
    after). Returns ``q (B, M, n_q)``, executed tips ``(B, M, 3)``
    = FK(q) and the IK error ``(B, M)`` (m), float64."""
    q, tip, err = execute_waypoints(robot, waypoints, first_restarts=restarts, restarts=restarts, tol=tol,
                                    from_rest=True)
    return q.double(), tip.double(), err.double()


def _disp(task: Task, contexts: Tensor, pts: Tensor) -> Tensor:
    ref = task.to_reference(contexts, pts.double())
    return ref - ref[:, :1]


def reference_displacement(task: Task, contexts: Tensor, keyframes: Tensor) -> Tensor:
    """``d̄ (M, 3)``: the mean displacement from the first keyframe, in the reference frame, of
    training keyframes ``(n, M, 3)`` with contexts ``(n, k)``."""
    return _disp(task, task.check_context(contexts), keyframes).mean(0)


def eight_scores(task: Task, contexts: Tensor, tips: Tensor, dbar: Tensor) -> Tensor:
    """The authors' eight score ``(n,)`` (m) of M-point curves ``tips (n, M, 3)`` (executed tips
    or a demonstration's keyframes) against the reference displacement ``dbar (M, 3)``."""
    d = _disp(task, task.check_context(contexts), tips)
    return frechet(d, dbar.expand_as(d))


def keyframe_scores(executed: Tensor, keyframes: Tensor) -> Tensor:
    """Discrete Fréchet ``(n,)`` (m) between executed tips and demonstrated keyframes, both
    ``(n, M, 3)``, in the robot frame (the double-sphere and anatomy score)."""
    return frechet(executed.double(), keyframes.double())


def oracle_keyframes(task: Task, contexts: Tensor, m: int) -> Tensor:
    """The noise-free ideal curve's ``m`` arc-length keyframes ``(n, m, 3)`` per context."""
    return torch.stack([resample_polyline(task.ideal_curve(k, 600), m) for k in task.check_context(contexts)])


def dense_execution(robot: TendonRobot, task: Task, contexts: Tensor, q: Tensor, per_segment: int = 20) -> dict:
    """This project's secondary metrics of executed configurations ``q (n, M, n_q)``: the dense
    executed curve (``q`` interpolated linearly between waypoints, ``β`` the shorter way round,
    FK at ``per_segment`` points per segment) against the ideal curve (discrete Fréchet, both
    resampled to the same number of points by arc length), and its largest distance from the
    task's surface. Returns ``{"dense_frechet_m": (n,), "off_surface_m": (n,), "dense": (n, P, 3)}``
    with ``P = per_segment (M − 1) + 1`` (every ``per_segment``-th point is an executed tip)."""
    n, M, nq = q.shape
    dq = robot.q_difference(q[:, 1:], q[:, :-1])
    s = torch.linspace(0, 1, per_segment + 1, dtype=q.dtype)[:-1]
    Q = (q[:, :-1, None] + s[None, None, :, None] * dq[:, :, None]).reshape(n, -1, nq)
    Q = robot.wrap_q(torch.cat((Q, q[:, -1:]), 1))
    with torch.no_grad():
        dense = robot.fk(Q.reshape(-1, nq).to(robot.dtype), check_bounds=False).tip.double().reshape(n, -1, 3)
    P = dense.shape[1]
    contexts = task.check_context(contexts)
    ideal = torch.stack([resample_polyline(task.ideal_curve(k, 4 * P), P) for k in contexts])
    arc = torch.stack([resample_polyline(d, P) for d in dense])
    off = torch.stack([task.environment(k).distance(d).max() for k, d in zip(contexts, dense)])
    return {"dense_frechet_m": frechet(arc, ideal), "off_surface_m": off, "dense": dense}
