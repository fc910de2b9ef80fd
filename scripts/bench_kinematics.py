#!/usr/bin/env python
"""Benchmark FK and IK; prints JSON.

    python scripts/bench_kinematics.py [--robot paper_plane] [--out bench.json] [--quick] [--compile] [--inductor] [--repeat K]

FK: configurations per second at B = 1, 64, 4096 in float64 and float32 (random tensions in the
bounds, the robot's default discretization). FK forward + backward (``fk_grad``: the gradient of
the tip and the positions with respect to q) at B = 288 and 4096, float64, and its ratio to a
forward-only FK of the same batch. IK: milliseconds per target for one target from rest, and for
1000 targets solved as one batch (targets are FK of random configurations, so all are reachable).
Times are medians of repeated runs after a warm-up. ``--compile`` adds the same FK rows and the
1000-target IK with ``TendonRobot(backend="c")`` (the C kernels as torch operators), and the
one-off build time of the first calls; ``--inductor`` adds FK rows with ``backend="inductor"``
(TorchInductor kernels). Each FK row names its ``backend``.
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

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402
from tdcr_torch.robot import TendonRobot, load_robot  # noqa: E402
from tdcr_torch.robot.ik import seed_table, solve_ik  # noqa: E402


def _time(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _random_q(robot, n, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_q, generator=g, dtype=torch.float64).to(robot.dtype)
    return robot.q_lower + (robot.q_upper - robot.q_lower) * u


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="paper_plane")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and IK targets")
    ap.add_argument("--compile", action="store_true",
                    help="also time TendonRobot(backend='c') (C kernels on the CPU; needs a C compiler)")
    ap.add_argument("--inductor", action="store_true",
                    help="also time TendonRobot(backend='inductor') (TorchInductor kernels; needs a C++ compiler)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="repeat the whole measurement K times in one process and report per-entry medians "
                         "(the runs are kept under 'runs'; compilation time is the first run's)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat: must be >= 1")
    spec = load_robot(args.robot)
    runs = [_measure(args, spec) for _ in range(args.repeat)]
    result = runs[0] if len(runs) == 1 else _median_of(runs)
    if len(runs) > 1:
        result["compile_first_call_s"] = runs[0]["compile_first_call_s"]
        result["repeats"] = len(runs)
        result["runs"] = runs
    print(json.dumps(result, indent=2))
    if args.out:
        write_json_atomic(args.out, result)


def _median_of(items: list):
    """Per-entry median of structurally equal results (numbers), first value otherwise."""
    a = items[0]
    if isinstance(a, dict):
        return {k: _median_of([x[k] for x in items]) for k in a}
    if isinstance(a, list):
        return [_median_of([x[i] for x in items]) for i in range(len(a))]
    if isinstance(a, (int, float)) and not isinstance(a, bool) and any(x != a for x in items):
        return statistics.median(items)
    return a


def _measure(args, spec) -> dict:
    result: dict = {
        "robot": spec.name,
        "n_nodes": spec.backbone.n_nodes,
        "n_q": spec.n_q,
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
        },
        "fk": [],
        "ik": {},
    }
    modes = ["eager"] + (["c"] if args.compile else []) + (["inductor"] if args.inductor else [])
    result["compile_first_call_s"] = {}
    result["fk_grad"] = []
    for backend in modes:
        for dtype in (torch.float64, torch.float32):
            robot = TendonRobot(spec, dtype=dtype, backend=backend)
            if backend != "eager":  # one-off build (C kernels) or compilation (TorchInductor, warm or cold cache)
                t = time.perf_counter()
                with torch.no_grad():
                    robot.fk(_random_q(robot, 2, seed=0))
                    robot.fk(_random_q(robot, 1, seed=0))
                result["compile_first_call_s"][f"{backend}_{str(dtype).replace('torch.', '')}"] = time.perf_counter() - t
            for B in (1, 64, 4096):
                q = _random_q(robot, B, seed=B)
                reps = 3 if args.quick else (50 if B == 1 else 20 if B == 64 else 5)
                with torch.no_grad():
                    dt = _time(lambda: robot.fk(q), reps)
                result["fk"].append({"dtype": str(dtype).replace("torch.", ""), "compiled": backend != "eager",
                                     "backend": backend, "batch": B,
                                     "ms_per_call": 1e3 * dt, "fk_per_second": B / dt})
            if dtype != torch.float64:
                continue
            for B in (288, 4096):  # forward + backward vs forward only, same batch
                q = _random_q(robot, B, seed=B)
                reps = 3 if args.quick else (10 if B == 288 else 3)

                def fwd_bwd():
                    qg = q.clone().requires_grad_(True)
                    res = robot.fk(qg)
                    (res.tip.sum() + res.positions.sum()).backward()

                with torch.no_grad():
                    t_f = _time(lambda: robot.fk(q), reps)
                t_fb = _time(fwd_bwd, reps)
                result["fk_grad"].append({"backend": backend, "dtype": "float64", "batch": B,
                                          "forward_ms": 1e3 * t_f, "forward_backward_ms": 1e3 * t_fb,
                                          "ratio": t_fb / t_f})
    robot = TendonRobot(spec, backend="eager")  # the eager rows
    q = _random_q(robot, 1, seed=7)
    tgt = robot.fk(q).tip
    reps = 3 if args.quick else 10
    t = time.perf_counter()
    seed_table(robot)  # the cold-start table, built once per robot
    t_table = time.perf_counter() - t
    t1 = _time(lambda: solve_ik(robot, tgt), reps)
    r1 = solve_ik(robot, tgt)
    home = robot.home()
    t0 = _time(lambda: solve_ik(robot, tgt, home), reps)
    r0 = solve_ik(robot, tgt, home)
    n = 200 if args.quick else 1000
    qs = _random_q(robot, n, seed=8)
    tgts = robot.fk(qs).tip
    t = time.perf_counter()
    rb = solve_ik(robot, tgts)
    tb = time.perf_counter() - t
    if args.compile:  # the same 1000 targets with the compiled FK inside the LM loop
        rc = TendonRobot(spec, backend="c")
        seed_table(rc)
        solve_ik(rc, tgts[:8])
        t = time.perf_counter()
        rbc = solve_ik(rc, tgts)
        result["ik_compiled"] = {"backend": rc.backend.name,
                                 "batch_total_s": time.perf_counter() - t,
                                 "batch_converged_fraction": float(rbc.converged.double().mean()),
                                 "single_cold_start_ms": 1e3 * _time(lambda: solve_ik(rc, tgt), reps)}
    result["ik"] = {
        "seed_table_build_s": t_table,
        "single_cold_start_ms": 1e3 * t1,
        "single_iterations": int(r1.iterations),
        "single_error_m": float(r1.error),
        "single_from_home_ms": 1e3 * t0,
        "single_from_home_iterations": int(r0.iterations),
        "batch_targets": n,
        "batch_total_s": tb,
        "batch_ms_per_target": 1e3 * tb / n,
        "batch_converged_fraction": float(rb.converged.double().mean()),
        "batch_reached_1e-4_fraction": float((rb.error <= 1e-4).double().mean()),
        "tolerance_m": 1e-5,
    }
    return result


if __name__ == "__main__":
    main()
