#!/usr/bin/env python
"""Latency-bound kinematics as ratios measured in one run; prints JSON.

    python scripts/bench_latency.py [--rounds 9] [--out docs/bench/latency.json] [--quick]

For each robot (``paper_plane``, ``paper_pleural``, ``rao2021_two_segment``; float64, the default
``"c"`` backend) and each FK path — ``fused`` (the one native call, ``csrc/fk.c``, what an FK that
records no graph runs) and ``stages`` (the per-stage operators, what it ran before and what an FK
with a graph still runs) — interleaved over ``--rounds`` rounds:

* ``fk_b1_us``: FK of one configuration (median of 200 calls per round);
* ``fk_4096_ms``: FK of 4096 random configurations (one call per round), and
  ``per_config_4096_us`` = that / 4096;
* ``b1_over_per_config``: the issue's ratio, FK at B = 1 over the per-configuration time at
  B = 4096, per round, then the median;
* ``fused_over_stages_4096``: throughput A/B at B = 4096, per round, median;
* ``busy``: FK of 4096 with another process spinning on one core over alone (interleaved rounds
  of alone and busy, medians), per path;
* ``fk_grad``: FK forward + backward (the gradient of the tip and all node positions, as
  ``scripts/bench_kinematics.py``) over a forward without a graph, at B = 288 and 4096, per round,
  median (a robot with insertion records the stages in both paths);
* ``ik_warm``: one IK solve of one target from a warm start (the solution for a target 1 mm
  away; ``solve_ik(..., restarts=0)``), median over 50 targets, its ratio to the FK at B = 1 of
  the same round, and its mean LM iterations.

Times are wall clock on this machine (two cores); the ratios are what the targets are stated
in (the host's speed drifts 2-4x between days). tdcr_torch is imported before torch, so its
``OMP_WAIT_POLICY=PASSIVE`` default applies.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import tdcr_torch  # noqa: E402,F401  (before torch: the package's OpenMP wait policy, as in the `tdcr` command)
import torch  # noqa: E402
from bench_busy import one_core_busy  # noqa: E402
from bench_kinematics import _time as _median_call  # noqa: E402  (a warm-up call, then the median of n)
from tdcr_torch.robot import TendonRobot  # noqa: E402
from tdcr_torch.robot.ik import solve_ik  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402

ROBOTS = ("paper_plane", "paper_pleural", "rao2021_two_segment")


def _once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _random_q(robot, n, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_q, generator=g, dtype=torch.float64).to(robot.dtype)
    return robot.q_lower + (robot.q_upper - robot.q_lower) * (0.05 + 0.9 * u)


def _set_path(robot, path: str) -> None:
    robot.backend.fused = path == "fused"  # an instance attribute over the class's


def _ik_cases(robot, n: int):
    """``n`` (target, warm start) pairs: the warm start solves a target 1 mm from the target."""
    q = _random_q(robot, n, 7)
    with torch.no_grad():
        tips = robot.fk(q).tip
    g = torch.Generator().manual_seed(8)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64).to(robot.dtype)
    targets = tips + 1e-3 * d / d.norm(dim=-1, keepdim=True)
    return list(zip(targets, q))


def measure(name: str, rounds: int, busy_rounds: int, n_ik: int) -> dict:
    robot = TendonRobot(name)
    q1 = _random_q(robot, 1, 1)
    qB = _random_q(robot, 4096, 2)
    cases = _ik_cases(robot, n_ik)
    paths = ("fused", "stages")
    rows = {p: {"fk_b1_us": [], "fk_4096_ms": [], "ratio": [], "ik_us": [], "ik_ratio": [], "ik_iters": []}
            for p in paths}
    ab = []
    grads = {p: {B: [] for B in (288, 4096)} for p in paths}
    qg = {B: _random_q(robot, B, 3 + B) for B in (288, 4096)}

    def fwd_bwd(q):
        x = q.clone().requires_grad_(True)
        res = robot.fk(x)
        (res.tip.sum() + res.positions.sum()).backward()

    for p in paths:
        _set_path(robot, p)
        fwd_bwd(qg[288])
    for _ in range(rounds):
        for p in paths:
            _set_path(robot, p)
            for B, q in qg.items():
                with torch.no_grad():
                    t_f = _median_call(lambda: robot.fk(q), 3)
                t_fb = _median_call(lambda: fwd_bwd(q), 3)
                grads[p][B].append((t_f, t_fb))
    with torch.no_grad():
        for p in paths:  # warm-up (builds, plans, seed tables)
            _set_path(robot, p)
            robot.fk(q1), robot.fk(qB)
            solve_ik(robot, cases[0][0], cases[0][1], restarts=0)
        for _ in range(rounds):
            t4 = {}
            for p in paths:
                _set_path(robot, p)
                b1 = _median_call(lambda: robot.fk(q1), 200)
                t4[p] = _once(lambda: robot.fk(qB))
                ik, iters = [], []
                for target, q0 in cases:
                    t = time.perf_counter()
                    res = solve_ik(robot, target, q0, restarts=0)
                    ik.append(time.perf_counter() - t)
                    iters.append(int(res.iterations))
                r = rows[p]
                r["fk_b1_us"].append(b1 * 1e6)
                r["fk_4096_ms"].append(t4[p] * 1e3)
                r["ratio"].append(b1 / (t4[p] / 4096))
                r["ik_us"].append(statistics.median(ik) * 1e6)
                r["ik_ratio"].append(statistics.median(ik) / b1)
                r["ik_iters"].append(statistics.mean(iters))
            ab.append(t4["stages"] / t4["fused"])
        busy = {}
        for p in paths:
            _set_path(robot, p)
            alone, loaded = [], []
            for _ in range(busy_rounds):
                alone.append(_median_call(lambda: robot.fk(qB), 3))
                with one_core_busy():
                    loaded.append(_median_call(lambda: robot.fk(qB), 3))
            busy[p] = {"alone_ms": statistics.median(alone) * 1e3, "busy_ms": statistics.median(loaded) * 1e3,
                       "busy_over_alone": statistics.median(b / a for a, b in zip(alone, loaded))}
        _set_path(robot, "fused")
    med = statistics.median
    out = {}
    for p in paths:
        r = rows[p]
        out[p] = {"fk_b1_us": med(r["fk_b1_us"]), "fk_4096_ms": med(r["fk_4096_ms"]),
                  "per_config_4096_us": med(r["fk_4096_ms"]) * 1e3 / 4096,
                  "b1_over_per_config": med(r["ratio"]),
                  "b1_over_per_config_range": [min(r["ratio"]), max(r["ratio"])],
                  "ik_warm_us": med(r["ik_us"]), "ik_warm_over_fk_b1": med(r["ik_ratio"]),
                  "ik_warm_mean_iterations": med(r["ik_iters"]), "busy": busy[p],
                  "fk_grad": {str(B): {"forward_ms": med(a for a, _ in v) * 1e3,
                                       "forward_backward_ms": med(b for _, b in v) * 1e3,
                                       "ratio": med(b / a for a, b in v)} for B, v in grads[p].items()}}
    out["fused_over_stages_4096_speedup"] = med(ab)
    out["fused_over_stages_4096_range"] = [min(ab), max(ab)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--busy-rounds", type=int, default=5)
    ap.add_argument("--ik-targets", type=int, default=50)
    ap.add_argument("--robots", default=",".join(ROBOTS))
    ap.add_argument("--quick", action="store_true", help="3 rounds, 2 busy rounds, 10 IK targets")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    if args.quick:
        args.rounds, args.busy_rounds, args.ik_targets = 3, 2, 10
    if min(args.rounds, args.busy_rounds, args.ik_targets) < 1:
        ap.error("--rounds, --busy-rounds, --ik-targets: must be >= 1")
    unknown = [n for n in args.robots.split(",") if n not in ROBOTS]
    if unknown:
        ap.error(f"--robots: unknown {', '.join(unknown)}; choose from {', '.join(ROBOTS)}")
    result = {"machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                          "processor": platform.processor() or platform.machine()},
              "rounds": args.rounds}
    for name in args.robots.split(","):
        result[name] = measure(name, args.rounds, args.busy_rounds, args.ik_targets)
        print(f"{name}: done", file=sys.stderr)
    print(json.dumps(result, indent=2))
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
