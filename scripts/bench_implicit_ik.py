#!/usr/bin/env python
"""The differentiable IK's implicit mode: float32 accuracy and cost, as JSON.

    python scripts/bench_implicit_ik.py [--repeat 5] [--out docs/bench/implicit_ik.json]

For 288 random targets (32 contexts × 9 waypoints) of each paper robot: the median and largest
per-row relative error of ``implicit_sensitivity`` (dq*/dx) in float32 against float64, and on
paper_plane the median wall time of a warm-started ``solve_ik`` alone and of
``ik_unrolled(..., backward_mode="implicit")`` forward + backward (same warm starts).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_kinematics import _time  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402
from tdcr_torch.robot import TendonRobot  # noqa: E402
from tdcr_torch.robot.ik import ik_unrolled, implicit_sensitivity, solve_ik  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"targets": 288}
    for name in ("paper_plane", "paper_pleural"):
        r64, r32 = TendonRobot(name), TendonRobot(name, dtype=torch.float32)
        g = torch.Generator().manual_seed(0)
        q = r64.q_lower + (r64.q_upper - r64.q_lower) * (0.1 + 0.8 * torch.rand(288, r64.n_q, generator=g,
                                                                                  dtype=torch.float64))
        S64 = implicit_sensitivity(r64, q)
        S32 = implicit_sensitivity(r32, q.float()).double()
        rel = (S32 - S64).norm(dim=-1) / S64.norm(dim=-1)
        res[name] = {"float32_row_error_median": float(rel.median()), "float32_row_error_max": float(rel.max())}
    r = TendonRobot("paper_plane")
    g = torch.Generator().manual_seed(0)
    q = r.q_lower + (r.q_upper - r.q_lower) * (0.1 + 0.8 * torch.rand(288, 5, generator=g, dtype=torch.float64))
    x = r.fk(q).tip
    q0 = torch.minimum(torch.maximum(q + 0.05 * (r.q_upper - r.q_lower) * torch.randn(288, 5, generator=g,
                                                                                      dtype=torch.float64),
                                     r.q_lower), r.q_upper)

    def implicit():
        t = x.clone().requires_grad_()
        ik_unrolled(r, t, q0, backward_mode="implicit").sum().backward()

    res["paper_plane"]["solve_ik_warm_s"] = _time(lambda: solve_ik(r, x, q0, restarts=0), args.repeat)
    res["paper_plane"]["implicit_forward_backward_s"] = _time(implicit, args.repeat)
    res["paper_plane"]["implicit_sensitivity_s"] = _time(lambda: implicit_sensitivity(r, q), args.repeat)
    print(write_json_atomic(args.out, res) if args.out else json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
