#!/usr/bin/env python
"""Profile the C kernels; prints JSON.

    python scripts/profile_native.py [--out profile.json] [--batch 4096] [--reps 10]

* ``build_s``: cold build time of the C kernels per dtype (an empty temporary cache) and the
  warm load time;
* ``fk_stages_ms``: FK (float64, default robot: C kernels) at ``--batch`` split into stages — the
  routing, the linear guess, the Newton iterations, the pose chain, the length integrands and the
  rest — as the mean over ``--reps`` calls of each stage's wall time (stages are timed by wrapping
  the functions the FK calls);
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


def _fk_stages(name: str, B: int, reps: int) -> dict:
    robot = TendonRobot(name)
    g = torch.Generator().manual_seed(0)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(B, robot.n_q, generator=g, dtype=torch.float64)
    times: dict = {}
    undo = []

    def wrap(owner, attr, label):
        fn = getattr(owner, attr)

        def timed(*a, **k):
            t = time.perf_counter()
            r = fn(*a, **k)
            times[label] = times.get(label, 0.0) + time.perf_counter() - t
            return r

        setattr(owner, attr, timed)
        undo.append((owner, attr, fn))

    for owner, attr, label in ((native, "routing_soa", "routing"), (statics, "linear_strain_guess_soa", "linear_guess"),
                               (native, "newton_solve", "newton"), (native, "pose_chain", "pose_chain"),
                               (native, "tendon_speeds", "length_integrands"), (robot, "_lengths", "length_sums")):
        wrap(owner, attr, label)
    try:
        with torch.no_grad():
            for _ in range(2):
                res = robot.fk(q)
            times.clear()
            t = time.perf_counter()
            for _ in range(reps):
                robot.fk(q)
            total = (time.perf_counter() - t) / reps
    finally:
        for owner, attr, fn in undo:
            setattr(owner, attr, fn)
    out = {k: 1e3 * v / reps for k, v in times.items()}
    out["rest"] = 1e3 * total - sum(out.values())
    out["total"] = 1e3 * total
    out["newton_iterations"] = int(res.iterations)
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
        "closest_point_ms": _closest_point(),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
