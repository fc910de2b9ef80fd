#!/usr/bin/env python
"""Accuracy of the fast FK path against the full Rucker ODE (torchdiffeq dopri5, rtol 1e-10),
of Chebyshev collocation against the pointwise grid solve, and against Rucker's original MATLAB
output; prints JSON.

    python scripts/accuracy_kinematics.py [--out accuracy.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402
from tdcr_torch.robot import TendonRobot, load_robot, robot_from_dict  # noqa: E402
from tdcr_torch.robot.cosserat_ode import fk_ode  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out: dict = {"vs_ode": [], "collocation_vs_grid": [], "vs_rucker_matlab": None}
    for name in ("paper_plane", "paper_pleural"):
        robot = TendonRobot(load_robot(name))
        g = torch.Generator().manual_seed(0)
        q = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(8, robot.n_q, generator=g, dtype=torch.float64)
        for S in (11, 21, 41, 81, 161):
            fast = robot.fk(q, n_nodes=S)
            ref = fk_ode(robot, q, n_nodes=S)
            out["vs_ode"].append({
                "robot": name, "n_nodes": S, "default": S == robot.spec.backbone.n_nodes,
                "max_node_position_error_m": float((fast.positions - ref["positions"]).norm(dim=-1).max()),
                "max_tip_error_m": float((fast.tip - ref["tip"]).norm(dim=-1).max()),
            })
        qc = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(64, robot.n_q, generator=g, dtype=torch.float64)
        grid = robot.fk(qc, n_colloc=0)
        for n in (16, 24, 32, 40, 48, 56, 80):
            col = robot.fk(qc, n_colloc=n)
            out["collocation_vs_grid"].append({
                "robot": name, "n_colloc": n, "default": n == robot.n_colloc,
                "max_node_position_error_m": float((col.positions - grid.positions).norm(dim=-1).max()),
                "max_u_error_per_m": float((col.u - grid.u).abs().max()),
            })
    csv = ROOT.parent / "shared" / "data" / "rucker_matlab_states.csv"
    if csv.exists():
        d = np.genfromtxt(csv, delimiter=",", names=True)
        spec = robot_from_dict(dict(
            backbone=dict(length=0.2, outer_radius=0.01, youngs_modulus=2.1e6, poisson_ratio=0.3, n_nodes=41),
            tendons=[dict(theta=c, distance=[0.01], max_tension=20.0)
                     for c in ([0, 0], [math.pi, 0], [math.pi / 2, 20], [-math.pi / 2, -20])]))
        res = TendonRobot(spec).fk(torch.tensor([2.0, 0.0, 20.0, 2.0], dtype=torch.float64))
        p = np.stack([d["p1"], d["p2"], d["p3"]], 1)
        out["vs_rucker_matlab"] = {
            "max_node_position_error_m": float(np.abs(res.positions.numpy() - p).max()),
            "max_tendon_length_error_m": float(np.abs(res.tendon_lengths.numpy()
                                                      - np.array([d[f"L{i}"][-1] for i in range(1, 5)])).max()),
        }
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
