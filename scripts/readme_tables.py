#!/usr/bin/env python
"""Print the README's tables (markdown) from the benchmark JSON files.

    python scripts/bench_kinematics.py --robot paper_plane --compile --repeat 3 --out docs/bench/kinematics_paper_plane.json
    python scripts/bench_kinematics.py --robot paper_pleural --compile --repeat 3 --out docs/bench/kinematics_paper_pleural.json
    python scripts/demos_measures.py           # docs/bench/demos.json
    python scripts/readme_tables.py            # FK table, the IK rows, then the demonstrator measures
    python scripts/readme_tables.py demos      # only the demonstrator measures
    python scripts/bench_latency.py --out docs/bench/latency.json
    python scripts/readme_tables.py latency    # only the latency table (one configuration, ratios in one run)
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LABEL = {"paper_plane": "paper_plane (S = 41, 32 collocation points)",
         "paper_pleural": "paper_pleural (S = 81, 48 collocation points, insertion + rotation)"}


def _fk_cell(runs, dtype, backend, batch):
    v = [next(r for r in run["fk"] if r["dtype"] == dtype and r["backend"] == backend and r["batch"] == batch)
         for run in runs]
    ms = statistics.median(x["ms_per_call"] for x in v)
    rate = [x["fk_per_second"] for x in v]
    return f"{ms:.3g} ms ({statistics.median(rate):,.0f}/s; runs {min(rate):,.0f}–{max(rate):,.0f})"


def demos_table() -> None:
    d = json.loads((ROOT / "docs" / "bench" / "demos.json").read_text())
    a0, ex = d["affine_level0"], d["exponent_level1"]
    mm = lambda x: f"{1e3 * x:.2f} mm"  # noqa: E731
    exp = lambda r: f"{r['exponent_mean']:.2f} ± {r['exponent_std']:.2f}"  # noqa: E731
    print("| measure (`scripts/demos_measures.py`) | target | measured |\n|---|---|---|")
    print(f"| affine (OLS) residual of the 9 keyframes, 40 eights, `--level 0`, the protocol's persona mix | ≥ 1 mm | "
          f"{mm(a0['mix']['affine_rms_m'])} (explained {100 * a0['mix']['affine_explained']:.2f} %) |")
    print("| the same, one persona alone | (≥ 1 mm) | " + ", ".join(
        f"{p} {mm(a0[p]['affine_rms_m'])}" for p in ("careful", "average", "hasty", "ideal")) + " |")
    print(f"| speed–curvature exponent, eight, 40 demonstrations, level 1 | −0.33 ± 0.08 | mix "
          f"{exp(d['affine_level1']['mix'])}; " + ", ".join(f"{p} {exp(ex[p])}" for p in ("careful", "average", "hasty"))
          + " |")
    c, f = d["continuity"], d["frame_invariance"]
    print("| largest step between 20 Hz samples, 30 pleural demonstrations | ≤ 3 mm | " + ", ".join(
        f"{k.replace('_', ' ')} {mm(v['max_step_m'])} (median {mm(v['median_step_m'])})" for k, v in c.items()) + " |")
    print("| same mesh in mm in another frame, mapped back: largest tip difference | ≤ 1e-5 m | " + ", ".join(
        f"{k.replace('_', ' ')} {v['max_tip_difference_m']:.1e} m" for k, v in f.items()) + " |")
    t = d["protocol_seconds"]
    print(f"| protocol generation (median of {d['machine']['repeat']}) | ≤ 2× (eight 9 s, pleural 12.8 s) | eight "
          f"{t['eight']:.1f} s, double sphere {t['double_sphere']:.1f} s, pleural {t['pleural']:.1f} s |")


def latency_table() -> None:
    d = json.loads((ROOT / "docs" / "bench" / "latency.json").read_text())
    print("| robot | FK path | FK at B = 1 | per configuration at B = 4096 | B = 1 / per configuration "
          "(target ≤ 15×) | one warm IK solve (iterations) | IK / FK at B = 1 (target ≤ 20×) | "
          "FK 4096, other core busy / alone (target ≤ 1.6×) | forward + backward / forward, B = 288 · 4096 "
          "(target ≤ 2×) |\n|---|---|---|---|---|---|---|---|---|")
    for robot in ("paper_plane", "paper_pleural", "rao2021_two_segment"):
        if robot not in d:
            continue
        for path in ("fused", "stages"):
            r = d[robot][path]
            lo, hi = r["b1_over_per_config_range"]
            g = r["fk_grad"]
            print(f"| {robot} | {'one call' if path == 'fused' else 'per-stage operators'} | {r['fk_b1_us']:.0f} µs | "
                  f"{r['per_config_4096_us']:.2f} µs | {r['b1_over_per_config']:.1f}× ({lo:.1f}–{hi:.1f}) | "
                  f"{r['ik_warm_us'] / 1e3:.2f} ms ({r['ik_warm_mean_iterations']:.1f}) | "
                  f"{r['ik_warm_over_fk_b1']:.1f}× | {r['busy']['busy_over_alone']:.2f}× | "
                  f"{g['288']['ratio']:.2f}× · {g['4096']['ratio']:.2f}× |")
    print()
    print("Throughput at B = 4096, one call over the per-stage operators: " + ", ".join(
        f"{robot} {d[robot]['fused_over_stages_4096_speedup']:.2f}× "
        f"({d[robot]['fused_over_stages_4096_range'][0]:.2f}–{d[robot]['fused_over_stages_4096_range'][1]:.2f})"
        for robot in ("paper_plane", "paper_pleural", "rao2021_two_segment") if robot in d) + ".")


def main() -> None:
    if sys.argv[1:] == ["demos"]:
        demos_table()
        return
    if sys.argv[1:] == ["latency"]:
        latency_table()
        return
    print("| robot | dtype | path | B = 1 | B = 64 | B = 4096 |\n|---|---|---|---|---|---|")
    ik = []
    for robot in ("paper_plane", "paper_pleural"):
        d = json.loads((ROOT / "docs" / "bench" / f"kinematics_{robot}.json").read_text())
        runs = d.get("runs") or [d]
        first = True
        for dtype in ("float64", "float32"):
            for backend in ("eager", "c"):
                cells = [_fk_cell(runs, dtype, backend, b) for b in (1, 64, 4096)]
                print(f"| {LABEL[robot] if first else robot} | {dtype} | {backend} | " + " | ".join(cells) + " |")
                first = False
        med = lambda f: statistics.median(f(r) for r in runs)  # noqa: E731
        rng = lambda f: f"{min(f(r) for r in runs):.3g}–{max(f(r) for r in runs):.3g}"  # noqa: E731
        ik.append((robot, f"one target, cold start: {med(lambda r: r['ik']['single_cold_start_ms']):.3g} ms eager "
                          f"({rng(lambda r: r['ik']['single_cold_start_ms'])}), c "
                          f"{med(lambda r: r['ik_compiled']['single_cold_start_ms']):.3g} ms "
                          f"({rng(lambda r: r['ik_compiled']['single_cold_start_ms'])}); 1000 targets: "
                          f"{med(lambda r: r['ik']['batch_total_s']):.3g} s eager, c "
                          f"{med(lambda r: r['ik_compiled']['batch_total_s']):.3g} s "
                          f"({rng(lambda r: r['ik_compiled']['batch_total_s'])}), converged "
                          f"{100 * min(r['ik_compiled']['batch_converged_fraction'] for r in runs):.1f} %"))
    print()
    for robot, line in ik:
        print(f"- {robot} IK: {line}")
    print()
    print("| robot | backend | B | FK forward | FK forward + backward | ratio (target ≤ 3×) |\n|---|---|---|---|---|---|")
    for robot in ("paper_plane", "paper_pleural"):
        d = json.loads((ROOT / "docs" / "bench" / f"kinematics_{robot}.json").read_text())
        runs = d.get("runs") or [d]
        for row in runs[0].get("fk_grad", []):
            vs = [next(r for r in run["fk_grad"] if r["backend"] == row["backend"] and r["batch"] == row["batch"])
                  for run in runs]
            ratio = [v["ratio"] for v in vs]
            print(f"| {robot} | {row['backend']} | {row['batch']} | "
                  f"{statistics.median(v['forward_ms'] for v in vs):.3g} ms | "
                  f"{statistics.median(v['forward_backward_ms'] for v in vs):.3g} ms | "
                  f"{statistics.median(ratio):.2f}× (runs {min(ratio):.2f}–{max(ratio):.2f}) |")
    print()
    demos_table()


if __name__ == "__main__":
    main()
