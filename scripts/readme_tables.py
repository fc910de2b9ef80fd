#!/usr/bin/env python
"""Print the README's kinematics timing tables (markdown) from the benchmark JSON files.

    python scripts/bench_kinematics.py --robot paper_plane --compile --repeat 3 --out docs/bench/kinematics_paper_plane.json
    python scripts/bench_kinematics.py --robot paper_pleural --compile --repeat 3 --out docs/bench/kinematics_paper_pleural.json
    python scripts/readme_tables.py            # FK table, then the IK rows
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LABEL = {"paper_plane": "paper_plane (S = 41, 32 collocation points)",
         "paper_pleural": "paper_pleural (S = 81, pointwise solve, insertion + rotation)"}


def _fk_cell(runs, dtype, backend, batch):
    v = [next(r for r in run["fk"] if r["dtype"] == dtype and r["backend"] == backend and r["batch"] == batch)
         for run in runs]
    ms = statistics.median(x["ms_per_call"] for x in v)
    rate = [x["fk_per_second"] for x in v]
    return f"{ms:.3g} ms ({statistics.median(rate):,.0f}/s; runs {min(rate):,.0f}–{max(rate):,.0f})"


def main() -> None:
    print("| robot | dtype | path | B = 1 | B = 64 | B = 4096 |\n|---|---|---|---|---|---|")
    ik = []
    for robot in ("paper_plane", "paper_pleural"):
        d = json.loads((ROOT / "docs" / "bench" / f"kinematics_{robot}.json").read_text())
        runs = d.get("runs") or [d]
        first = True
        for dtype in ("float64", "float32"):
            for backend in ("eager", "native"):
                cells = [_fk_cell(runs, dtype, backend, b) for b in (1, 64, 4096)]
                print(f"| {LABEL[robot] if first else robot} | {dtype} | {backend} | " + " | ".join(cells) + " |")
                first = False
        med = lambda f: statistics.median(f(r) for r in runs)  # noqa: E731
        rng = lambda f: f"{min(f(r) for r in runs):.3g}–{max(f(r) for r in runs):.3g}"  # noqa: E731
        ik.append((robot, f"one target, cold start: {med(lambda r: r['ik']['single_cold_start_ms']):.3g} ms eager "
                          f"({rng(lambda r: r['ik']['single_cold_start_ms'])}), native "
                          f"{med(lambda r: r['ik_compiled']['single_cold_start_ms']):.3g} ms "
                          f"({rng(lambda r: r['ik_compiled']['single_cold_start_ms'])}); 1000 targets: "
                          f"{med(lambda r: r['ik']['batch_total_s']):.3g} s eager, native "
                          f"{med(lambda r: r['ik_compiled']['batch_total_s']):.3g} s "
                          f"({rng(lambda r: r['ik_compiled']['batch_total_s'])}), converged "
                          f"{100 * min(r['ik_compiled']['batch_converged_fraction'] for r in runs):.1f} %"))
    print()
    for robot, line in ik:
        print(f"- {robot} IK: {line}")


if __name__ == "__main__":
    main()
