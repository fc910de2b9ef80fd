"""Measures of how human-like a set of demonstrations is (``tdcr demos show``, the tests, and
``scripts/demos_measures.py``).

* :func:`speed_curvature_exponent`: the fitted slope of ``log v`` against ``log κ`` along a
  recorded tip path (the two-thirds power law predicts ``−1/3``);
* :func:`affine_fit`: how much of the keyframes' variance an ordinary least-squares affine map of
  the context explains, and the RMS residual it leaves (an affine demonstrator is learnt
  perfectly by a linear model);
* :func:`max_step`: the largest jump between consecutive samples;
* :func:`plane_extent_ratio`: a planar figure's width and height relative to the intended ones
  (corner cutting rounds a lobe and shrinks it).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["speed_and_curvature", "speed_curvature_exponent", "affine_fit", "max_step", "plane_extent_ratio"]


def _gauss_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 (``sigma`` in samples), edges mirrored."""
    r = max(1, int(math.ceil(4 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    xp = np.pad(x, ((r, r), (0, 0)), mode="reflect")
    return np.stack([np.convolve(xp[:, j], k, mode="valid") for j in range(x.shape[1])], -1)


def speed_and_curvature(t: Tensor, tip: Tensor, smooth_s: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """Speed ``(T,)`` (m/s) and curvature ``κ = |ẋ × ẍ| / |ẋ|³`` ``(T,)`` (1/m) of a tip path
    ``tip (T, 3)`` sampled at ``t (T,)``, after a Gaussian smoothing of ``smooth_s`` s (tremor
    at 8–12 Hz removed); derivatives by central differences."""
    tt = t.double().numpy()
    Xs = _gauss_smooth(tip.double().numpy(), smooth_s / float(np.median(np.diff(tt))))
    v = np.gradient(Xs, tt, axis=0)
    a = np.gradient(v, tt, axis=0)
    sp = np.linalg.norm(v, axis=1)
    return sp, np.linalg.norm(np.cross(v, a), axis=1) / np.maximum(sp, 1e-12) ** 3


def speed_curvature_exponent(t: Tensor, tip: Tensor, smooth_s: float = 0.06, trim: float = 0.05,
                             min_speed: float = 0.2, curvature_quantiles: tuple[float, float] = (0.1, 0.98)) -> float:
    """Fitted exponent ``b`` of ``v ∝ κ^b`` along a tip path ``tip (T, 3)`` sampled at ``t (T,)``.

    The path is smoothed with a Gaussian of ``smooth_s`` s (tremor at 8–12 Hz removed), speed and
    curvature ``κ = |ẋ × ẍ| / |ẋ|³`` come from central differences; samples in the first and
    last ``trim`` of the duration, slower than ``min_speed`` × the median speed (pauses, starts
    and stops) or outside the ``curvature_quantiles`` of ``κ`` (inflections, where the law does
    not hold) are left out; ``b`` is the ordinary least-squares slope of ``log v`` on ``log κ``.
    The two-thirds power law predicts ``b = −1/3``."""
    tt = t.double().numpy()
    sp, kap = speed_and_curvature(t, tip, smooth_s)
    T = tt[-1] - tt[0]
    keep = (tt > tt[0] + trim * T) & (tt < tt[-1] - trim * T) & (sp > min_speed * np.median(sp))
    lo, hi = np.quantile(kap[keep], curvature_quantiles)
    keep &= (kap >= lo) & (kap <= hi) & (kap > 0)
    if keep.sum() < 10:
        raise ValueError("speed_curvature_exponent: fewer than 10 usable samples")
    x, y = np.log(kap[keep]), np.log(sp[keep])
    return float(np.polyfit(x, y, 1)[0])


def affine_fit(contexts: Tensor, keyframes: Tensor) -> dict:
    """Ordinary least-squares fit of keyframes ``(n, M, 3)`` (m) as an affine function of the
    contexts ``(n, k)`` (their constant last entry is the intercept).

    Returns ``explained`` (share of the keyframes' variance about their mean that the fit
    explains, 1 − SSR/SST), ``rms_m`` (RMS over demonstrations and keyframes of the residual's
    norm, m; not corrected for the ``k`` fitted parameters), ``rms_per_keyframe_m`` (``M``
    values) and ``n``."""
    K = contexts.double()
    Y = keyframes.double().reshape(len(K), -1)
    W = torch.linalg.lstsq(K, Y, driver="gelsd").solution
    res = (Y - K @ W).reshape(keyframes.shape)
    sst = float(((Y - Y.mean(0)) ** 2).sum())
    ssr = float((res ** 2).sum())
    per = torch.sqrt((res ** 2).sum(-1).mean(0))
    return {"explained": 1 - ssr / sst if sst > 0 else 1.0, "rms_m": float(torch.sqrt((res ** 2).sum(-1).mean())),
            "rms_per_keyframe_m": per.tolist(), "n": int(len(K))}


def max_step(tip: Tensor) -> float:
    """Largest distance (m) between consecutive samples of ``tip (T, 3)``."""
    return float(torch.linalg.vector_norm(tip[1:] - tip[:-1], dim=-1).max()) if len(tip) > 1 else 0.0


def plane_extent_ratio(task, kappa: Tensor, tip: Tensor) -> tuple[float, float]:
    """For a task on a plane (the eight): the recorded figure's extent along the plane's width
    and height axes divided by the context's ``w`` and ``h``."""
    c = task.plane.to_plane(tip.double())
    k = task.check_context(kappa)
    return (float((c[:, 0].max() - c[:, 0].min()) / k[3]), float((c[:, 2].max() - c[:, 2].min()) / k[4]))
