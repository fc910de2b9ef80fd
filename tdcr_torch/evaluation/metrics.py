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
* **The task's metric** (:class:`Metric`, made by :meth:`tdcr_torch.tasks.base.Task.metric`):
  :class:`KeyframeFrechet` by default, :class:`ReferenceDisplacement` for the eight; each knows
  its reference band (the human band of the eight, the oracle floor of the others).
* **Reference curve and spread** (:func:`reference_curve`, :func:`spread_to_ideal`): the paper's
  human band of a set of demonstrations (the eight's procedure on dense tips, resampled by arc
  length in the reference frame), and each demonstration's distance to its own ideal curve.
* **The whole motion and the whole body** (this project's, :func:`motion_metrics`): the
  continuous motion (:func:`tdcr_torch.planning.motion.execute_motion`) against the held-out
  demonstration's whole recorded path (discrete Fréchet, both resampled by arc length), its
  largest distance off the surface and largest tip step, and the body's penetration into the
  tissue (centerline and tube, :mod:`tdcr_torch.tasks.clearance`).
* **Dense executed curve** (this project's, :func:`dense_execution`): the configurations
  interpolated linearly between consecutive waypoints (``β`` along the shorter way round), FK
  at 20 points per segment; its Fréchet distance to the ideal curve and how far it leaves the
  task's surface.

All distances in metres.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..planning.execute import execute_waypoints
from ..robot import TendonRobot
from dataclasses import dataclass

from ..tasks.base import Task, densify, resample_polyline
from ..tasks.clearance import PENETRATION_LIMIT
from .frechet import frechet

__all__ = ["execute_from_rest", "reference_displacement", "eight_scores", "keyframe_scores", "oracle_keyframes",
           "nonlinearity", "dense_execution", "Metric", "KeyframeFrechet", "ReferenceDisplacement", "ReferenceCurve",
           "reference_curve", "spread_to_ideal", "motion_metrics", "PENETRATION_LIMIT"]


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


@dataclass
class ReferenceCurve:
    """``displacement (M, 3)``: the mean displacement from the start in the reference frame (m);
    ``scores (n,)``: each demonstration's Fréchet distance to it (m); ``mean``/``std`` of scores."""

    displacement: Tensor
    scores: Tensor

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def std(self) -> float:
        return float(self.scores.std(unbiased=False)) if len(self.scores) > 1 else 0.0


def reference_curve(task: Task, contexts: Tensor, tips: list[Tensor], m: int = 100) -> ReferenceCurve:
    """The paper's reference curve of a set of demonstrations and their scores (Sec. V-A): each
    demonstration mapped into the task's reference frame (:meth:`Task.to_reference`) and
    resampled there to ``m`` points by arc length; ``d̄`` the mean displacement from the start; each
    scored by the Fréchet distance of its displacement to ``d̄`` (the eight's human band).

    Args:
        task: defines the reference frame.
        contexts: ``(n, k)``.
        tips: ``n`` tip polylines ``(T_i, 3)`` (m).
        m: points per demonstration.
    """
    contexts = task.check_context(contexts)
    if contexts.ndim != 2 or len(tips) != contexts.shape[0] or len(tips) == 0:
        raise ValueError("reference_curve: expected contexts (n, k) and n >= 1 tip polylines")
    X = torch.stack([resample_polyline(task.to_reference(k, p[None].double())[0], m) for k, p in zip(contexts, tips)])
    disp = X - X[:, :1]
    mean = disp.mean(0)
    return ReferenceCurve(displacement=mean, scores=frechet(disp, mean.expand_as(disp)))


def spread_to_ideal(task: Task, contexts: Tensor, tips: list[Tensor], m: int = 100) -> Tensor:
    """Fréchet distance ``(n,)`` (m) of each demonstration to its context's ideal curve (both
    resampled to ``m`` points by arc length): the spread of tasks whose curves share no shape
    after normalization (spheres, anatomy)."""
    contexts = task.check_context(contexts)
    A = torch.stack([resample_polyline(p.double(), m) for p in tips])
    B = torch.stack([resample_polyline(task.ideal_curve(k, 4 * m), m) for k in contexts])
    return frechet(A, B)


def nonlinearity(task: Task, contexts: Tensor, keyframes: Tensor) -> dict[str, float]:
    """How nonlinearly a task's context acts, against how precisely people trace it, on
    demonstrations ``contexts (n, k)`` with ``keyframes (n, M, 3)`` (m):

    * ``affine_residual_m``: the RMS distance of the ideal curve's M keyframes to their best
      affine fit in κ (minimum-norm least squares, so dependent context columns are harmless),
    * ``demo_spread_m``: the RMS distance of the demonstrations' keyframes to the ideal ones,
    * ``ratio``: the first over the second (≥ 3: the context's nonlinearity stands well above
      the demonstrations' own noise; issue 21's gate for the ablation line)."""
    K = task.check_context(contexts)
    ideal = oracle_keyframes(task, K, keyframes.shape[-2])
    Y = ideal.reshape(len(K), -1)
    from ..models.ridge import PINV_RTOL

    fit = K @ (torch.linalg.pinv(K, rtol=PINV_RTOL) @ Y)
    res = float((Y - fit).reshape(ideal.shape).norm(dim=-1).pow(2).mean().sqrt())
    spread = float((keyframes.double() - ideal).norm(dim=-1).pow(2).mean().sqrt())
    return {"affine_residual_m": res, "demo_spread_m": spread, "ratio": res / spread if spread > 0 else float("inf")}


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


class Metric:
    """The paper's score of a task (m per context), made by :meth:`Task.metric`.

    Args:
        task: the task.
        train_contexts, train_keyframes: the training demonstrations ``(n, k)``, ``(n, M, 3)``,
            for a metric defined by them (:attr:`needs_training`).
    """

    name = "metric"
    needs_training = False
    #: what the executed ideal curve's keyframes are under this metric, the name of their row in
    #: the experiments: ``oracle`` where they are a floor, ``reference`` where not
    ideal_label = "oracle"

    def __init__(self, task: Task, train_contexts: Tensor | None = None, train_keyframes: Tensor | None = None):
        self.task = task
        self.train_contexts, self.train_keyframes = train_contexts, train_keyframes

    def __call__(self, contexts: Tensor, tips: Tensor, keyframes: Tensor) -> Tensor:
        """Scores ``(n,)`` (m) of M-point curves ``tips (n, M, 3)`` (executed tips, or
        demonstrations' keyframes) for ``contexts (n, k)`` against the held-out demonstrations'
        ``keyframes (n, M, 3)``."""
        raise NotImplementedError

    def secondary(self, contexts: Tensor, tips: Tensor, keyframes: Tensor) -> dict[str, Tensor]:
        """Scores reported beside the paper's (column name -> ``(n,)``, m); none by default."""
        return {}

    def human_band(self, contexts: Tensor, keyframes: Tensor) -> dict[str, Tensor] | None:
        """The demonstrations' own scores, ``{"train": (n_train,), "held_out": (n,)}``, where the
        metric compares with something other than the demonstration itself; else ``None``."""
        return None

    def oracle_floor(self, contexts: Tensor, keyframes: Tensor) -> Tensor | None:
        """The score ``(n,)`` of the noise-free ideal curve's keyframes (not executed), where it is
        a floor no model of the context can beat; else ``None``."""
        return None

    def reference_spread(self, contexts: Tensor, tips: list[Tensor]) -> ReferenceCurve | None:
        """The paper's reference curve of a set of demonstrations (``tips``: dense polylines), where
        the task's curves share one shape in the reference frame; else ``None``."""
        return None

    def describe(self) -> dict:
        """Plain-type values the metric was defined by (saved with results)."""
        return {}


class KeyframeFrechet(Metric):
    """The double-sphere and anatomy score: the discrete Fréchet distance between the executed
    tips and the held-out demonstration's M keyframes, in the robot frame; the ideal curve's
    keyframes are the oracle floor."""

    name = "keyframe_frechet"

    def __call__(self, contexts, tips, keyframes):
        return keyframe_scores(tips, keyframes)

    def oracle_floor(self, contexts, keyframes):
        if not self.task.has_ideal_curve:
            return None
        return keyframe_scores(oracle_keyframes(self.task, contexts, keyframes.shape[-2]), keyframes)


class ReferenceDisplacement(Metric):
    """The authors' eight score (:func:`eight_scores`) against the reference displacement ``d̄`` of
    the training demonstrations (:func:`reference_displacement`); the human band is the
    demonstrations' own score, training and held out.

    It scores the shape of the displacement from the executed start only, so it cannot see where
    the eight is drawn, and the ideal curve is no floor under it (a model's eight can match the
    training demonstrations' mean displacement better than the ideal eight does): its row is the
    ``reference``. Beside it, :meth:`secondary` gives the position-aware score: the keyframe
    Fréchet distance to the held-out demonstration in the robot frame (``position_m``)."""

    name = "eight_reference_frechet"
    needs_training = True
    ideal_label = "reference"

    @property
    def displacement(self) -> Tensor:
        """``d̄ (M, 3)`` (m, reference frame)."""
        if self.train_contexts is None or len(self.train_contexts) == 0:
            raise ValueError(f"{self.name}: needs training demonstrations (the reference displacement)")
        if not hasattr(self, "_dbar"):
            self._dbar = reference_displacement(self.task, self.train_contexts, self.train_keyframes)
        return self._dbar

    def __call__(self, contexts, tips, keyframes=None):
        return eight_scores(self.task, contexts, tips, self.displacement)

    def secondary(self, contexts, tips, keyframes):
        return {"position_m": keyframe_scores(tips, keyframes)}

    def human_band(self, contexts, keyframes):
        return {"train": self(self.train_contexts, self.train_keyframes), "held_out": self(contexts, keyframes)}

    def reference_spread(self, contexts, tips):
        return reference_curve(self.task, contexts, tips)

    def describe(self):
        return {"reference_displacement": self.displacement.tolist()}


def dense_execution(robot: TendonRobot, task: Task, contexts: Tensor, q: Tensor, per_segment: int = 20) -> dict:
    """This project's secondary metrics of executed configurations ``q (n, M, n_q)``: the dense
    executed curve (``q`` interpolated linearly between waypoints, ``β`` the shorter way round,
    FK at ``per_segment`` points per segment) against the ideal curve (discrete Fréchet, both
    resampled to the same number of points by arc length), and its largest distance from the
    task's surface. Returns ``{"dense_frechet_m": (n,) (``None`` for a task without an ideal curve),
    "off_surface_m": (n,), "dense": (n, P, 3)}``
    with ``P = per_segment (M − 1) + 1`` (every ``per_segment``-th point is an executed tip)."""
    n, M, nq = q.shape
    Q = robot.wrap_q(densify(q, per_segment - 1, robot.q_difference))
    with torch.no_grad():
        dense = robot.fk(Q.reshape(-1, nq).to(robot.dtype), check_bounds=False).tip.double().reshape(n, -1, 3)
    P = dense.shape[1]
    contexts = task.check_context(contexts)
    off = torch.stack([task.environment(k).distance(d).max() for k, d in zip(contexts, dense)])
    if not task.has_ideal_curve:  # a recorded-only task (the scene): nothing ideal to compare with
        return {"dense_frechet_m": None, "off_surface_m": off, "dense": dense}
    ideal = torch.stack([resample_polyline(task.ideal_curve(k, 4 * P), P) for k in contexts])
    arc = torch.stack([resample_polyline(d, P) for d in dense])
    return {"dense_frechet_m": frechet(arc, ideal), "off_surface_m": off, "dense": dense}


def motion_metrics(task: Task, contexts: Tensor, motion, demo_paths: list[Tensor] | None = None,
                   points: int = 200) -> dict[str, Tensor]:
    """Per context ``(n,)`` (m unless said): ``motion_frechet_to_demo_m`` (the motion's executed tips
    against the demonstration's recorded tip path ``demo_paths[i] (T_i, 3)``, both resampled to
    ``points`` by arc length; absent without ``demo_paths``), ``motion_off_surface_m`` (largest
    distance of an executed tip from the task's surface), ``motion_max_tip_step_m``,
    ``motion_max_error_m`` (largest tracking error), ``body_penetration_m`` and
    ``body_penetration_tube_m`` (the body's largest penetration into the tissue over the motion)
    and ``motion_share_penetrating`` (the share of steps with the centerline deeper than
    :data:`PENETRATION_LIMIT`), for a :class:`~tdcr_torch.planning.motion.Motion` of ``n`` rows
    executed with the task's environments; each row read up to its last waypoint (a batch's
    shorter motions hold it until the longest ends)."""
    contexts = task.check_context(contexts)
    ends = (motion.waypoint_steps[..., -1] + 1).tolist()  # each row's steps
    tips = [t[:e] for t, e in zip(motion.tip.double(), ends)]
    out: dict[str, Tensor] = {}
    if demo_paths is not None:
        A = torch.stack([resample_polyline(t, points) for t in tips])
        B = torch.stack([resample_polyline(p.double(), points) for p in demo_paths])
        out["motion_frechet_to_demo_m"] = frechet(A, B)
    out["motion_off_surface_m"] = torch.stack([task.environment(k).distance(t).max() for k, t in zip(contexts, tips)])
    out["motion_max_tip_step_m"] = motion.max_tip_step.double()
    out["motion_max_error_m"] = motion.error.amax(-1).double()
    if motion.penetration is not None:
        out["body_penetration_m"] = motion.penetration.amax(-1).double()
        out["body_penetration_tube_m"] = motion.tube.amax(-1).double()
        out["motion_share_penetrating"] = torch.stack([(p[:e] > PENETRATION_LIMIT).double().mean()
                                                       for p, e in zip(motion.penetration, ends)])
    return out
