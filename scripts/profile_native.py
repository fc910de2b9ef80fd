#!/usr/bin/env python
"""Profile the C kernels; prints JSON.

    python scripts/profile_native.py [--out profile.json] [--batch 4096] [--reps 10]

* ``build_s``: cold build time of the C kernels per dtype (an empty temporary cache) and the
  warm load time;
* ``fk_stages_ms``: FK (float64, default robot: C kernels) at ``--batch`` by the per-stage
  operators (what an FK that records a graph on a robot with insertion runs) split into stages —
  the routing, the linear guess, the Newton iterations, the pose chain, the length integrands and
  the rest — as the mean over ``--reps`` calls of each stage's wall time (stages are timed by
  wrapping the functions the FK calls); ``fk_one_call_ms``: the same FK as one native call (what
  an FK without a graph runs), its C call and the rest;
* ``latency_us``: where single-configuration work spends its time, per call, in microseconds:
  one IK solve from a warm start (a target 1 mm away, 50 targets), one training step's solve (the
  implicit IK of 360 targets 0.1 mm from their warm starts, with the starts' tips and Jacobians,
  as the eight's robot terms, 20 calls), one teleop tick (the eight's
  session, the handle moved 0.5 mm per tick, 100 ticks) and one step of the planner's continuous
  motion (``planning.motion.execute_motion`` of a 9-waypoint plan, 1 mm steps, no environment),
  each split into the native FK (+ Jacobian) calls, the native LM solves (``native.lm_one``: one
  call per single-target solve, its trials' FK and steps inside; ``native.lm_batch``: one call
  per batched solve), the LM steps on host floats
  (the Python loop, where the native solve declines) and the rest (Python and torch around them);
* ``closest_point_ms``: closest point on the default pleural mesh for 84 and 1000 query points, the C
  kernel against the torch form (the reference), with the largest difference of the points.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tdcr_torch.robot import TendonRobot, statics  # noqa: E402
from tdcr_torch.robot._fused import native  # noqa: E402
from tdcr_torch.utils import cbuild  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402


def _build_times() -> dict:
    out = {}
    old = os.environ.get("TDCR_CACHE_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["TDCR_CACHE_DIR"] = tmp
        try:
            csrc = Path(native.__file__).with_name("csrc")
            for real in ("double", "float"):
                t = time.perf_counter()
                for src, d in (("pose_chain.c", {}), ("routing.c", {}), ("strain_local.c", {"NT": 5})):
                    cbuild.build(csrc / src, {"REAL": real, **d})
                out[f"cold_{real}"] = time.perf_counter() - t
            t = time.perf_counter()
            cbuild.build(csrc / "pose_chain.c", {"REAL": "double"})
            out["warm_lookup"] = time.perf_counter() - t
        finally:
            if old is None:
                os.environ.pop("TDCR_CACHE_DIR", None)
            else:
                os.environ["TDCR_CACHE_DIR"] = old
    return out


class _Timer:
    """Wall time of wrapped functions, by label (nested calls are counted in both)."""

    def __init__(self):
        self.times: dict = {}
        self.undo: list = []

    def wrap(self, owner, attr, label):
        fn = getattr(owner, attr)

        def timed(*a, **k):
            t = time.perf_counter()
            r = fn(*a, **k)
            self.times[label] = self.times.get(label, 0.0) + time.perf_counter() - t
            return r

        setattr(owner, attr, timed)
        self.undo.append((owner, attr, fn))

    def restore(self):
        for owner, attr, fn in reversed(self.undo):
            setattr(owner, attr, fn)


def _fk_stages(name: str, B: int, reps: int) -> dict:
    robot = TendonRobot(name)
    robot.backend.fused = False  # the per-stage operators
    g = torch.Generator().manual_seed(0)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(B, robot.n_q, generator=g, dtype=torch.float64)
    tm = _Timer()
    for owner, attr, label in ((native, "routing_soa", "routing"), (statics, "linear_strain_guess_soa", "linear_guess"),
                               (native, "newton_solve", "newton"), (native, "pose_chain", "pose_chain"),
                               (native, "tendon_speeds", "length_integrands"), (robot, "_lengths", "length_sums")):
        tm.wrap(owner, attr, label)
    try:
        with torch.no_grad():
            for _ in range(2):
                res = robot.fk(q)
            tm.times.clear()
            t = time.perf_counter()
            for _ in range(reps):
                robot.fk(q)
            total = (time.perf_counter() - t) / reps
    finally:
        tm.restore()
    out = {k: 1e3 * v / reps for k, v in tm.times.items()}
    out["rest"] = 1e3 * total - sum(out.values())
    out["total"] = 1e3 * total
    out["newton_iterations"] = int(res.iterations)
    return out


def _fk_one_call(name: str, B: int, reps: int) -> dict:
    robot = TendonRobot(name)
    g = torch.Generator().manual_seed(0)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(B, robot.n_q, generator=g, dtype=torch.float64)
    tm = _Timer()
    tm.wrap(native, "fk_forward", "native_call")
    try:
        with torch.no_grad():
            robot.fk(q), robot.fk(q)
            tm.times.clear()
            t = time.perf_counter()
            for _ in range(reps):
                robot.fk(q)
            total = (time.perf_counter() - t) / reps
    finally:
        tm.restore()
    c = tm.times["native_call"] / reps
    return {"native_call": 1e3 * c, "rest": 1e3 * (total - c), "total": 1e3 * total}


def _split(tm: _Timer, total: float, n: int) -> dict:
    out = {k: 1e6 * v / n for k, v in tm.times.items()}
    out["rest"] = 1e6 * total / n - sum(out.values())
    out["total"] = 1e6 * total / n
    return out


def _latency() -> dict:
    import tempfile

    from tdcr_torch.planning.motion import execute_motion
    from tdcr_torch.robot import ik as ikmod
    from tdcr_torch.tasks import load_task
    from tdcr_torch.teleop.session import TeleopSession

    out = {}
    robot = TendonRobot("paper_plane")
    g = torch.Generator().manual_seed(7)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * (0.05 + 0.9 * torch.rand(50, robot.n_q, generator=g,
                                                                                   dtype=torch.float64))
    with torch.no_grad():
        tips = robot.fk(q).tip
    d = torch.randn(50, 3, generator=g, dtype=torch.float64)
    targets = tips + 1e-3 * d / d.norm(dim=-1, keepdim=True)
    task = load_task("eight")
    with tempfile.TemporaryDirectory() as tmp:
        session = TeleopSession(task, tmp + "/rec", n=1, robot=robot)
        start = session.handle.clone()
        path = [start + torch.tensor([0.0005 * i, 0.0002 * i, 0.0], dtype=torch.float64) for i in range(100)]
        qa = q[:2].clone()
        qa[1] = qa[0] + 0.3 * (qa[1] - qa[0])
        with torch.no_grad():
            ends = robot.fk(torch.stack([qa[0] + (qa[1] - qa[0]) * t for t in torch.linspace(0, 1, 9).tolist()])).tip
        from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

        qb = robot.q_lower + (robot.q_upper - robot.q_lower) * (0.05 + 0.9 * torch.rand(360, robot.n_q, generator=g,
                                                                                        dtype=torch.float64))
        tb, Jb = tip_jacobian_sensitivity(robot, qb)
        db = torch.randn(360, 3, generator=g, dtype=torch.float64)
        xb = tb + 1e-4 * db / db.norm(dim=-1, keepdim=True)
        train = dict(tol=1e-5, max_iter=20, restarts=0, q0_tip_jacobian=(tb, Jb))
        for label, run, n in (
                ("ik_warm_solve", lambda: [ikmod.solve_ik(robot, targets[i], q[i], restarts=0) for i in range(50)], 50),
                ("training_solve", lambda: [ikmod.implicit_ik(robot, xb, qb, **train) for _ in range(20)], 20),
                ("teleop_tick", lambda: [(session.set_handle(p), session.tick()) for p in path], 100),
                ("motion_step", lambda: execute_motion(robot, ends[None], qa[:1], environment=None), None)):
            run()  # warm up
            tm = _Timer()
            tm.wrap(native, "fk_forward", "native_fk_and_jacobian")
            tm.wrap(native, "lm_one", "native_lm_solve")
            tm.wrap(native, "lm_batch", "native_lm_batch")
            tm.wrap(ikmod, "_lm_step_host", "lm_step")
            try:
                t = time.perf_counter()
                res = run()
                total = time.perf_counter() - t
            finally:
                tm.restore()
            steps = n if n is not None else int(res.q.shape[1]) - 1
            out[label] = _split(tm, total, steps)
            out[label]["per"] = {"ik_warm_solve": "solve", "training_solve": "solve of 360 targets",
                                 "teleop_tick": "tick"}.get(label, "step")
            out[label]["calls"] = steps
    return out


def _closest_point() -> dict:
    from tdcr_torch.tasks.anatomy import default_pleural_mesh

    mesh = default_pleural_mesh()
    lo, hi = mesh.bounds
    g = torch.Generator().manual_seed(0)
    out = {"faces": len(mesh.faces)}
    for n in (84, 1000):
        p = lo - 0.1 * (hi - lo) + 1.2 * (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64)
        mesh.closest_point(p)  # build / warm up
        t = time.perf_counter()
        qa, _ = mesh.closest_point(p)
        tc = time.perf_counter() - t
        t = time.perf_counter()
        qb, _ = mesh.closest_point(p, native=False)
        tt = time.perf_counter() - t
        out[str(n)] = {"c_ms": 1e3 * tc, "torch_ms": 1e3 * tt, "max_point_difference_m": float((qa - qb).abs().max())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=10)
    args = ap.parse_args()
    if args.batch < 1 or args.reps < 1:
        ap.error("--batch and --reps: must be >= 1")
    if not native.available(torch.float64, 5):
        sys.exit("profile_native: the C kernels cannot be built here (no C compiler?)")
    result = {
        "machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count()},
        "build_s": _build_times(),
        "fk_stages_ms": {n: _fk_stages(n, args.batch, args.reps) for n in ("paper_plane", "paper_pleural")},
        "fk_one_call_ms": {n: _fk_one_call(n, args.batch, args.reps) for n in ("paper_plane", "paper_pleural")},
        "latency_us": _latency(),
        "closest_point_ms": _closest_point(),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
