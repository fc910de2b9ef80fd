"""Reference curves and the human spread of a set of demonstrations.

The paper's procedure for the figure-eight (Sec. V-A):

1. map each demonstration into the task's reference frame (:meth:`Task.to_reference`; for the
   eight ``p' = p_ref + (p − p_ref) / (40 w, 1, 40 h)``);
2. resample each to ``M`` waypoints by arc length and average the *displacement* of each
   waypoint from the demonstration's start: ``d̄_j = mean_i (X_ij − X_i0)``;
3. score each demonstration's discrete Fréchet distance (of its displacement polyline) to
   ``d̄``. The mean ± std of these scores is the *human band* learned policies are compared with.

For tasks whose curves do not share a shape after normalization (spheres, anatomy), the spread is
each demonstration's Fréchet distance to its own context's ideal curve
(:func:`spread_to_ideal`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..evaluation.frechet import frechet
from ..tasks.base import Task, resample_polyline

__all__ = ["ReferenceCurve", "reference_curve", "spread_to_ideal"]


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
    """The paper's reference curve and scores.

    Args:
        task: defines the reference frame.
        contexts: ``(n, k)``.
        tips: ``n`` tip polylines ``(T_i, 3)`` (m).
        m: waypoints per demonstration (arc-length resampling).
    """
    contexts = task.check_context(contexts)
    if contexts.ndim != 2 or len(tips) != contexts.shape[0] or len(tips) == 0:
        raise ValueError("reference_curve: expected contexts (n, k) and n >= 1 tip polylines")
    X = torch.stack([resample_polyline(task.to_reference(k, p[None].double())[0], m) for k, p in zip(contexts, tips)])
    disp = X - X[:, :1]
    mean = disp.mean(0)
    scores = frechet(disp, mean.expand_as(disp))
    return ReferenceCurve(displacement=mean, scores=scores)


def spread_to_ideal(task: Task, contexts: Tensor, tips: list[Tensor], m: int = 100) -> Tensor:
    """Fréchet distance ``(n,)`` (m) of each demonstration to its context's ideal curve (both
    resampled to ``m`` points by arc length)."""
    contexts = task.check_context(contexts)
    A = torch.stack([resample_polyline(p.double(), m) for p in tips])
    B = torch.stack([resample_polyline(task.ideal_curve(k, 4 * m), m) for k in contexts])
    return frechet(A, B)
