"""Discrete Fréchet distance (Eiter & Mannila 1994), batched in torch.

``frechet(P, Q)`` for polylines ``P (..., n, d)`` and ``Q (..., m, d)`` returns ``(...)``: the
coupling distance of the vertex sequences (the measure the paper scores curves with; equal to
``similaritymeasures.frechet_dist``). The dynamic programme

    C[i, j] = max(d(P_i, Q_j), min(C[i−1, j], C[i−1, j−1], C[i, j−1]))

runs over the ``n + m − 1`` anti-diagonals, each updated for the whole batch at once.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["frechet"]


def frechet(P: Tensor, Q: Tensor) -> Tensor:
    """Discrete Fréchet distance between polylines ``(..., n, d)`` and ``(..., m, d)`` -> ``(...)``.

    Batch dimensions broadcast. Units are those of the points (m).
    """
    P = torch.as_tensor(P)
    Q = torch.as_tensor(Q, dtype=P.dtype)
    if P.ndim < 2 or Q.ndim < 2 or P.shape[-1] != Q.shape[-1]:
        raise ValueError(f"frechet: expected (..., n, d) and (..., m, d), got {tuple(P.shape)} and {tuple(Q.shape)}")
    n, m = P.shape[-2], Q.shape[-2]
    if n == 0 or m == 0:
        raise ValueError("frechet: empty polyline")
    D = torch.cdist(P, Q) if P.shape[:-2] == Q.shape[:-2] else torch.linalg.vector_norm(
        P[..., :, None, :] - Q[..., None, :, :], dim=-1)
    batch = D.shape[:-2]
    inf = torch.tensor(float("inf"), dtype=D.dtype, device=D.device)
    # C stored by anti-diagonal k = i + j, indexed by i (rows); entries outside the grid are inf
    prev2 = None  # diagonal k-2
    prev = None  # diagonal k-1
    ii = torch.arange(n, device=D.device)
    for k in range(n + m - 1):
        j = k - ii
        valid = (j >= 0) & (j < m)
        d = torch.where(valid, D[..., ii, j.clamp(0, m - 1)], inf)
        if k == 0:
            cur = torch.where(ii == 0, d, inf)
        else:
            up = prev  # C[i, j-1] is on diagonal k-1 at row i
            left = torch.cat((inf.expand(*batch, 1), prev[..., :-1]), -1)  # C[i-1, j]: row i-1
            diag = (torch.cat((inf.expand(*batch, 1), prev2[..., :-1]), -1) if prev2 is not None
                    else inf.expand(*batch, n))  # C[i-1, j-1]: diagonal k-2, row i-1
            best = torch.minimum(torch.minimum(up, left), diag)
            cur = torch.where(valid, torch.maximum(d, best), inf)
        prev2, prev = prev, cur
    return prev[..., n - 1]
