"""Chebyshev–Lobatto collocation on the unit interval: points, interpolation, quadrature.

The strains of a tendon robot with polynomial/helical routing are smooth (analytic) functions of
arc length, so solving the local equilibrium at a few Chebyshev points and interpolating
(barycentric Lagrange form) is spectrally accurate and far cheaper than solving at every
integration point (the idea of Orekhov & Simaan's collocation + Magnus approach). Everything here
is computed once in float64 NumPy and cached as tensors by the caller.

When it pays (``backbone.n_colloc`` in the robot spec; measured over 64 random configurations in
the full tension range against the pointwise solve on the 81-point grid):

* paper_plane (helices wind 4 rad): 16 points -> positions 4e-8 m, u 9e-4 1/m; 24 -> 2e-10 m,
  4e-6 1/m; 32 -> 1e-12 m, 1e-7 1/m (the shipped setting).
* paper_pleural (helices wind 10 rad, curvature up to 180 1/m at full tension): 56 points ->
  1e-9 m but u 2e-4 1/m; 80 -> u 1e-5 1/m, so it ships with the grid solve (``n_colloc: 0``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["lobatto_points", "interp_matrix", "clenshaw_curtis_weights"]


def lobatto_points(n: int) -> np.ndarray:
    """``n ≥ 2`` Chebyshev–Lobatto points on ``[0, 1]``, increasing, endpoints included. ``(n,)``."""
    if n < 2:
        raise ValueError(f"collocation points: need at least 2, got {n}")
    return 0.5 * (1.0 - np.cos(np.pi * np.arange(n) / (n - 1)))


def interp_matrix(n: int, targets: np.ndarray) -> np.ndarray:
    """Matrix ``M (T, n)`` with ``f(targets) ≈ M @ f(lobatto_points(n))`` (barycentric form)."""
    x = lobatto_points(n)
    w = (-1.0) ** np.arange(n)
    w[0] *= 0.5
    w[-1] *= 0.5
    t = np.asarray(targets, dtype=np.float64)[:, None]
    d = t - x[None]
    hit = np.isclose(d, 0.0, atol=1e-15, rtol=0.0)
    d = np.where(hit, 1.0, d)
    k = w[None] / d
    M = k / k.sum(1, keepdims=True)
    rows = hit.any(1)
    M[rows] = hit[rows].astype(np.float64)
    return M


def clenshaw_curtis_weights(n: int) -> np.ndarray:
    """Quadrature weights ``(n,)`` on the Lobatto points: ``∫_0^1 f ≈ w @ f(points)``."""
    x = 2.0 * lobatto_points(n) - 1.0
    V = np.polynomial.chebyshev.chebvander(x, n - 1)  # (n, n): T_j(x_k)
    j = np.arange(n)
    intT = np.zeros(n)
    even = j % 2 == 0
    intT[even] = 2.0 / (1.0 - j[even].astype(np.float64) ** 2)
    # ∫_{-1}^{1} f = intT @ c,  c = V^{-1} f  ->  weights = V^{-T} intT; /2 maps to [0, 1]
    return 0.5 * np.linalg.solve(V.T, intT)
