"""``reports/README.md``: the paper's claims with holds / does not hold, computed from the
reports' CSVs, and the deviations from the paper and the authors' code."""

from __future__ import annotations

import csv
from pathlib import Path

from ...utils.io import write_text_atomic
from .specs import PAPER
from .tables import summary

__all__ = ["DEVIATIONS", "write_claims"]


DEVIATIONS = [
    ("demonstrations", "one person at a haptic device", "scripted personas (careful / average / hasty, equal mix) "
     "with the movement model of `tdcr_torch/demos/human.py`", "no human recordings are shipped; the persona model and "
     "its sources are documented, and `tdcr teleop` records real ones"),
    ("robot and IK", "the lab's C++ Cosserat FK and `interactive_control` IK", "this project's Cosserat statics and "
     "bounded damped least squares; a waypoint missed from its warm start is retried from up to 4 random starts",
     "a single local solve of this IK from rest stalls at the zero-tension bound for about half the eights"),
    ("eight test contexts", "`pure_test_eight_trajectory_r.py` repeats one fixed context 50 times; the training "
     "script draws 50 random ones", "fresh contexts from the task's sampler for every dataset seed",
     "a score over one context says nothing about generalisation"),
    ("model selection", "the best of ten training runs, chosen on the test set", "every run reported (dataset seeds "
     "× network initialisations), nothing chosen on test contexts", "selection on the test set flatters the result"),
    ("network recipe", "Keras ReLU MLP, Adam 0.01, batch 32, 3000 epochs, raw contexts", "that recipe (`mlp_authors`) "
     "and this project's (`mlp_project`: standardized, Adam 0.003, full batch, 400 epochs), both reported", ""),
    ("human band", "the training demonstrations scored against their own mean (in-sample)", "that (`human_train`) and "
     "the held-out demonstrations (`human_held_out`)", "the held-out band is what a new demonstration scores"),
    ("eight plane", "the plane y = −0.12 m (x–z axes)", "a plane tilted 0.9 rad along the paper_plane robot's "
     "reachable shell; the reference map along its axes", "this robot model's workspace"),
    ("anatomy", "a patient pleural mesh", "the stand-in anatomy (the real mesh works with `--mesh`, not used here)",
     "patient data is not shipped with the project"),
    ("D subsets (Fig. 3)", "the first D of the recorded demonstrations", "nested subsets of one pool per dataset seed",
     "the same, with several pools"),
]


def _means(path: Path) -> dict[tuple, dict]:
    rows = list(csv.DictReader(path.open()))
    return summary([{**r, "n_demos": int(r["n_demos"]), "run": int(r["run"]), "score_m": float(r["score_m"])}
                    for r in rows])


def write_claims(out: str | Path = "reports") -> Path:
    """``out/README.md``: the reports, the paper's claims with holds / does not hold and the
    numbers, and the deviations from the paper and the authors' code."""
    out = Path(out)
    mm = lambda s: f"{1e3 * s['mean']:.1f} ± {1e3 * s['std_runs']:.1f} mm"  # noqa: E731
    lines = ["# Reports: the paper's experiments on the persona demonstrations", "",
             "Made by `tdcr experiments all` (see each report for the commit and wall time). Scores in mm, "
             "mean over contexts and runs ± std of the run means; the authors' metrics "
             "(`tdcr_torch/evaluation/metrics.py`).", "",
             "- [Table I](table1.md): network architectures on the eight, D = 50",
             "- [Fig. 3](fig3.md): error against the number of demonstrations on the eight",
             "- [Fig. 5](fig5.md): the double sphere and the anatomy"] + (
             ["- [Training through the robot](robot.md) (`tdcr experiments robot`, not one of the paper's): tip MSE "
              "alone vs + L_config / L_exec"] if (out / "robot.md").exists() else []) + ["", "## Claims", "",
             "| the paper's claim | here | numbers |", "|---|---|---|"]
    have = {n: (out / f"{n}.csv").exists() for n in PAPER}
    if have["fig3"]:
        f3 = _means(out / "fig3.csv")
        Dmax = max(k[3] for k in f3)
        get = lambda m, D=Dmax: f3.get(("eight", m, "2x128" if m.startswith("mlp") else "", D))  # noqa: E731
        lin = get("ridge")
        others = {m: get(m) for m in ("kernel_ridge", "mlp_authors", "mlp_project")}
        worst = all(lin["mean"] >= o["mean"] for o in others.values() if o)
        lines.append(f"| linear (ridge) is worst (eight, D = {Dmax}) | {'holds' if worst else 'does not hold'} | ridge "
                     f"{mm(lin)}; " + "; ".join(f"{m} {mm(o)}" for m, o in others.items() if o) + " |")
        kr, mp = others["kernel_ridge"], others["mlp_project"]
        close = abs(kr["mean"] - mp["mean"]) <= max(kr["std_runs"], mp["std_runs"], 0.1 * mp["mean"])
        lines.append(f"| RBF ≈ network on the eight | {'holds' if close else 'does not hold'} | kernel ridge {mm(kr)}, "
                     f"network (project recipe) {mm(mp)}, (authors' recipe) {mm(others['mlp_authors'])} |")
        hb = get("human_held_out")
        within = [m for m in ("mlp_authors", "mlp_project") if others[m]["mean"] <= hb["mean"] + hb["std_contexts"]]
        lines.append(f"| the network at D = {Dmax} is within the human spread | "
                     f"{'holds' if within else 'does not hold'} ({', '.join(within) or 'neither recipe'}) | held-out "
                     f"human band {1e3 * hb['mean']:.1f} ± {1e3 * hb['std_contexts']:.1f} mm (over demonstrations); "
                     f"network {mm(others['mlp_authors'])} (authors), {mm(others['mlp_project'])} (project) |")
        trend = []
        for m in ("ridge", "kernel_ridge", "mlp_authors", "mlp_project"):
            ks = sorted((k for k in f3 if k[1] == m), key=lambda k: k[3])
            ys = [f3[k]["mean"] for k in ks]
            trend.append((m, ys[0] > ys[-1], ys[0], ys[-1], ks[0][3], ks[-1][3]))
        falls = all(t[1] for t in trend)
        lines.append(f"| error falls with D | {'holds' if falls else 'does not hold for ' + ', '.join(t[0] for t in trend if not t[1])} | "
                     + "; ".join(f"{m} {1e3 * a:.1f} → {1e3 * b:.1f} mm (D {d0} → {d1})" for m, _, a, b, d0, d1 in trend)
                     + " |")
    if have["fig5"]:
        f5 = _means(out / "fig5.csv")
        for t in ("double_sphere", "pleural"):
            cand = {k[1]: f5[k] for k in f5 if k[0] == t and k[1] in ("ridge", "kernel_ridge", "mlp_authors",
                                                                        "mlp_project", "gmr", "linear_ols")}
            if not cand:
                continue
            best = min(cand, key=lambda m: cand[m]["mean"])
            ok = best.startswith("mlp")
            orc = next((f5[k] for k in f5 if k[0] == t and k[1] == "oracle"), None)
            lines.append(f"| the network is best on the {t.replace('_', ' ')} | {'holds' if ok else 'does not hold'} "
                         f"(best: {best}) | " + "; ".join(f"{m} {mm(s)}" for m, s in sorted(cand.items(), key=lambda x: x[1]['mean']))
                         + (f"; oracle floor {mm(orc)}" if orc else "") + " |")
    lines += ["", "## Deviations from the paper and the authors' code", "",
              "| what | paper / authors' code | here | why |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in DEVIATIONS]
    p = out / "README.md"
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p
