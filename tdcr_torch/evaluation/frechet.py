"""Discrete Fréchet distance (Eiter & Mannila 1994), batched in torch.

``frechet(P, Q)`` for polylines ``P (..., n, d)`` and ``Q (..., m, d)`` returns ``(...)``: the
coupling distance of the vertex sequences (the measure the paper scores curves with; equal to
``similaritymeasures.frechet_dist``). The dynamic programme

    C[i, j] = max(d(P_i, Q_j), min(C[i−1, j], C[i−1, j−1], C[i, j−1]))

is computed by a C kernel (``csrc/frechet.c``: one row of the table at a time per pair, pairs
split over threads) for float64 CPU tensors that need no gradient, and otherwise by the torch
form, which runs over the ``n + m − 1`` anti-diagonals, each updated for the whole batch at once
(the reference; differentiable almost everywhere). Pairs of different lengths: pass padded
batches and the lengths (``p_len``, ``q_len``).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["frechet"]


def _native():
    from ..utils import cbuild

    p, i64 = ctypes.c_void_p, ctypes.c_int64
    return cbuild.function(Path(__file__).with_name("csrc") / "frechet.c", "tdcr_frechet",
                           (i64, i64, i64, i64, p, p, p, p, p, ctypes.c_int), "Fréchet")


def frechet(P: Tensor, Q: Tensor, p_len: Tensor | None = None, q_len: Tensor | None = None,
            native: bool = True) -> Tensor:
    """Discrete Fréchet distance between polylines ``(..., n, d)`` and ``(..., m, d)`` -> ``(...)``.

    Batch dimensions broadcast. Units are those of the points (m). ``p_len``, ``q_len``
    (``(...)`` integers, optional): pair ``b`` uses only its first ``p_len[b]`` / ``q_len[b]``
    points (padded batches of curves of different lengths). ``native=False`` forces the torch
    form.
    """
    P = torch.as_tensor(P)
    Q = torch.as_tensor(Q, dtype=P.dtype)
    if P.ndim < 2 or Q.ndim < 2 or P.shape[-1] != Q.shape[-1]:
        raise ValueError(f"frechet: expected (..., n, d) and (..., m, d), got {tuple(P.shape)} and {tuple(Q.shape)}")
    n, m = P.shape[-2], Q.shape[-2]
    if n == 0 or m == 0:
        raise ValueError("frechet: empty polyline")
    batch = torch.broadcast_shapes(P.shape[:-2], Q.shape[:-2])
    if p_len is not None or q_len is not None:
        pl = torch.as_tensor(n if p_len is None else p_len, dtype=torch.int64).expand(batch).reshape(-1)
        ql = torch.as_tensor(m if q_len is None else q_len, dtype=torch.int64).expand(batch).reshape(-1)
        if bool((pl < 1).any() | (pl > n).any() | (ql < 1).any() | (ql > m).any()):
            raise ValueError(f"frechet: lengths must be in [1, {n}] and [1, {m}]")
    else:
        pl = ql = None
    grad = torch.is_grad_enabled() and (P.requires_grad or Q.requires_grad)
    fn = _native() if native and not grad and P.device.type == "cpu" else None
    if fn is not None:
        Pb = P.expand(*batch, n, P.shape[-1]).reshape(-1, n, P.shape[-1]).to(torch.float64).contiguous()
        Qb = Q.expand(*batch, m, Q.shape[-1]).reshape(-1, m, Q.shape[-1]).to(torch.float64).contiguous()
        B = Pb.shape[0]
        pl_ = torch.full((B,), n, dtype=torch.int64) if pl is None else pl.contiguous()
        ql_ = torch.full((B,), m, dtype=torch.int64) if ql is None else ql.contiguous()
        out = torch.empty(B, dtype=torch.float64)
        from ..utils.threads import threads_for

        with threads_for(B * n * m) as nt:
            fn(B, n, m, Pb.shape[-1], Pb.data_ptr(), pl_.data_ptr(), Qb.data_ptr(), ql_.data_ptr(), out.data_ptr(), nt)
        return out.reshape(batch).to(P.dtype)
    if pl is not None:  # the torch form, pair by pair
        Pb = P.expand(*batch, n, P.shape[-1]).reshape(-1, n, P.shape[-1])
        Qb = Q.expand(*batch, m, Q.shape[-1]).reshape(-1, m, Q.shape[-1])
        return torch.stack([_frechet_torch(a[:i], b[:j]) for a, b, i, j in zip(Pb, Qb, pl.tolist(), ql.tolist())]
                           ).reshape(batch)
    return _frechet_torch(P, Q)


def _frechet_torch(P: Tensor, Q: Tensor) -> Tensor:
    n, m = P.shape[-2], Q.shape[-2]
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
