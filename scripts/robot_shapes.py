#!/usr/bin/env python
"""Backbone shapes of a robot for a few tension sets, as a PNG (docs/robots.md's figure).

    python scripts/robot_shapes.py [--robot rao2021_two_segment] [--out docs/figures/rao2021_shapes.png]

Each tension set is drawn in 3D (metres) with the tendon terminations marked. A tendon that
runs to the tip bends every segment it passes through, so segment 2 alone needs segment 1's
tendons to cancel it there; opposite bends make an S, which a one-segment robot cannot.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tdcr_torch.robot import TendonRobot  # noqa: E402

SETS = {  # rao2021_two_segment: tendons 1-3 end at 0.2 m (θ = 0, ±2π/3), 4-6 at the tip (θ = −π/3, π/3, π)
    "τ1 = 3 N: segment 1 bends, segment 2 straight": [3, 0, 0, 0, 0, 0],
    "τ6 = 3 N: a tip tendon bends both segments": [0, 0, 0, 0, 0, 3],
    "τ1 = τ6 = 4 N: τ1 cancels τ6 in segment 1": [4, 0, 0, 0, 0, 4],
    "τ1 = 6, τ6 = 3 N: an S": [6, 0, 0, 0, 0, 3],
    "τ2 = 3, τ4 = 2 N: out of the plane": [0, 3, 0, 2, 0, 0],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="rao2021_two_segment")
    ap.add_argument("--out", default=str(ROOT / "docs/figures/rao2021_shapes.png"))
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdcr_torch.evaluation.plots import save_figure

    rob = TendonRobot(args.robot)
    if rob.n_q != 6:
        raise SystemExit(f"--robot: the default tension sets are for a 6-tendon robot, {args.robot} has n_q = {rob.n_q}")
    q = torch.tensor(list(SETS.values()), dtype=rob.dtype)
    res = rob.fk(q, n_nodes=161)
    ends = sorted(set(e for e in rob.spec.tendon_ends if e < rob.length))
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    for (label, _), pos, sig in zip(SETS.items(), res.positions, res.sigma):
        line, = ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], lw=2, label=label)
        for e in ends:
            k = int((sig - e).abs().argmin())
            ax.scatter(*pos[k].tolist(), color=line.get_color(), marker="o", s=25)
        ax.scatter(*pos[-1].tolist(), color=line.get_color(), marker="^", s=30)
    ax.plot([0, 0], [0, 0], [0, rob.length], "k:", lw=1, label="straight (τ = 0)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    lim = rob.length / 2
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(0, rob.length)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title(f"{rob.spec.name}: backbone shapes (o: segment-1 termination, ^: tip)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    print(save_figure(fig, args.out, dpi=110))


if __name__ == "__main__":
    main()
