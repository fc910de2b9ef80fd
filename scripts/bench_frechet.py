#!/usr/bin/env python
"""Discrete Fréchet speed: ``tdcr_torch.evaluation.frechet`` (C kernel, and its torch form) against
``similaritymeasures.frechet_dist`` in the same run, on 1000 pairs of 200-point curves (random
walks, float64), quiet and with another process keeping one core busy; median of ``--repeat``.
similaritymeasures is timed on ``--sm-pairs`` pairs and scaled to 1000 (it is a per-pair loop).
Also the largest difference to similaritymeasures, for equal and for unequal lengths.

    python scripts/bench_frechet.py [--repeat 3] [--out docs/bench/frechet.json]

The target (experiments issue): >= 75x faster than similaritymeasures, equal to it <= 1e-12.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_busy import one_core_busy  # noqa: E402
from bench_kinematics import _time  # noqa: E402  (median of repeats after a warm-up call)
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402
from tdcr_torch.evaluation.frechet import frechet  # noqa: E402


def measure(P, Q, sm, n_sm, repeat):
    c = _time(lambda: frechet(P, Q), repeat)
    t = _time(lambda: frechet(P, Q, native=False), max(1, repeat // 2))
    t0 = time.perf_counter()
    for i in range(n_sm):
        sm.frechet_dist(P[i].numpy(), Q[i].numpy())
    s = (time.perf_counter() - t0) * len(P) / n_sm
    return {"native_s": c, "torch_s": t, "similaritymeasures_s": s, "speedup_native": s / c, "speedup_torch": s / t}


def main():
    import similaritymeasures as sm

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sm-pairs", type=int, default=100)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    P = torch.randn(1000, 200, 3, generator=g, dtype=torch.float64).cumsum(1) * 1e-3
    Q = torch.randn(1000, 200, 3, generator=g, dtype=torch.float64).cumsum(1) * 1e-3
    frechet(P[:2], Q[:2])  # build the kernel
    n = args.sm_pairs
    ref = np.array([sm.frechet_dist(P[i].numpy(), Q[i].numpy()) for i in range(n)])
    pl = torch.randint(2, 201, (n,), generator=g)
    ql = torch.randint(2, 201, (n,), generator=g)
    ref_r = np.array([sm.frechet_dist(P[i, :pl[i]].numpy(), Q[i, :ql[i]].numpy()) for i in range(n)])
    res = {"pairs": 1000, "points": 200, "max_abs_diff_equal_lengths_m": float(np.abs(frechet(P[:n], Q[:n]).numpy() - ref).max()),
           "max_abs_diff_unequal_lengths_m": float(np.abs(frechet(P[:n], Q[:n], pl, ql).numpy() - ref_r).max()),
           "quiet": measure(P, Q, sm, n, args.repeat)}
    with one_core_busy():
        res["one_core_busy"] = measure(P, Q, sm, n, args.repeat)
    print(write_json_atomic(args.out, res) if args.out else json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
