"""The markdown of each experiment's report (below the shared heading) and the summary it is
made from."""

from __future__ import annotations

import numpy as np

__all__ = ["summary", "score_table", "robot_table"]


def summary(rows) -> dict:
    """(task, model, arch, n_demos) -> mean, median and std over contexts (pooled), std of the
    run means (m), and ``ik_misses``: the executions with a waypoint missed by more than
    :data:`~.controls.UNREACHABLE_M` (of ``contexts``; rows without an IK error count as none)."""
    from .controls import UNREACHABLE_M

    groups: dict[tuple, dict[int, list]] = {}
    misses: dict[tuple, int] = {}
    for r in rows:
        key = (r["task"], r["model"], r["arch"], r["n_demos"])
        groups.setdefault(key, {}).setdefault(r["run"], []).append(r["score_m"])
        e = r.get("max_ik_error_m")
        misses[key] = misses.get(key, 0) + int(e not in (None, "") and float(e) > UNREACHABLE_M)
    out = {}
    for key, runs in groups.items():
        allv = np.concatenate([np.asarray(v) for v in runs.values()])
        means = np.array([np.mean(v) for v in runs.values()])
        out[key] = {"mean": float(allv.mean()), "median": float(np.median(allv)), "std_contexts": float(allv.std()),
                    "std_runs": float(means.std()), "runs": len(runs), "contexts": int(allv.size),
                    "ik_misses": misses[key]}
    return out


def score_table(spec, rows, summ, budget, png, shots) -> list[str]:
    """The paper's experiments: a row per (task, model, arch, D), the figures, how it is scored."""
    from .controls import UNREACHABLE_M

    lines = ["| task | model | arch | D | mean (mm) | median (mm) | std over contexts (mm) | std of run means (mm) | "
             "runs | IK misses |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k in sorted(summ, key=lambda k: (k[0], k[3], summ[k]["mean"])):
        s = summ[k]
        miss = "–" if k[1].startswith("human") else f"{s['ik_misses']} / {s['contexts']}"
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {1e3 * s['mean']:.2f} | {1e3 * s['median']:.2f} | "
                     f"{1e3 * s['std_contexts']:.2f} | {1e3 * s['std_runs']:.2f} | {s['runs']} | {miss} |")
    lines += ["", f"IK misses: executions (of all contexts × runs) with a waypoint the IK missed by more than "
              f"{1e3 * UNREACHABLE_M:g} mm; runs: dataset seeds × initialisations."]
    return lines + ["", f"![{spec.name}]({png.name})", ""] + (
        [f"![{spec.name}: executed]({shots.name})", ""] if shots else []) + [
        "Scores: the authors' metrics (`tdcr_torch/evaluation/metrics.py`); eight: Fréchet of the executed "
        "tips' displacement to the training demonstrations' mean displacement in the reference frame; double "
        "sphere and anatomy: Fréchet of the executed tips to the held-out demonstration's keyframes. The "
        "original picked the best of ten training runs on the test set; here every run is reported."]


def robot_table(spec, rows, summ, budget, png, shots) -> list[str]:
    """The robot experiment: what was trained and how it was selected, then per (task, D,
    variant) the score, the paired difference to the tip-only network (same dataset seed and
    test contexts), the unreachable share, the training time and the selected epoch."""
    from .controls import UNREACHABLE_M, robot_settings

    cfg = {t: robot_settings(t) for t in spec.tasks}
    lines = [
        "The trajectory network (2×128, standardized, Adam, full batch, "
        f"{budget.project_epochs} epochs) on the tip MSE alone (`mlp_tip`) and with the robot terms of "
        "`tdcr_torch/training/robot_loss.py` (`mlp_config`: + λ_q L_config, `mlp_exec`: + λ_exec L_exec, "
        "`mlp_robot`: both), the λ's and IK settings of `configs/<task>/mlp_robot.yaml` (" +
        "; ".join(f"{t}: λ_q = {c['lambda_config']:g}, λ_exec = {c['lambda_exec']:g}" for t, c in cfg.items()) +
        "). Each run trains on the first 4/5 of its D demonstrations and keeps the epoch with the lowest "
        "tip MSE on the last 1/5 (every 20 epochs): selection on validation data only, the same rule for "
        "every variant. Scores: the authors' metrics; unreachable: executed IK error above "
        f"{1e3 * UNREACHABLE_M:g} mm; Δ: the variant's run mean minus the tip-only run mean on the same "
        "dataset seed and test contexts, mean ± std over the runs.", ""]
    by: dict[tuple, dict[int, list]] = {}
    for r in rows:
        by.setdefault((r["task"], r["n_demos"], r["model"]), {}).setdefault(r["run"], []).append(r)
    lines += ["| task | D | variant | score (mm) | Δ vs tip-only (mm, paired) | unreachable waypoints | "
              "train time (s) | best epoch (mean over runs) |", "|---|---|---|---|---|---|---|---|"]
    base_model = spec.models[0]
    for (task, D, model) in sorted(by, key=lambda k: (k[0], k[1], spec.models.index(k[2]))):
        runs = by[(task, D, model)]
        s = summ[(task, model, "2x128", D)]
        base = by.get((task, D, base_model), {})
        diffs = [np.mean([x["score_m"] for x in runs[k]]) - np.mean([x["score_m"] for x in base[k]])
                 for k in runs if k in base]
        unr = np.mean([x["unreachable_share"] for v in runs.values() for x in v])
        ts = np.mean([v[0]["train_s"] for v in runs.values()])
        ep = np.mean([v[0]["best_epoch"] for v in runs.values()])
        d = "–" if model == base_model else f"{1e3 * np.mean(diffs):+.2f} ± {1e3 * np.std(diffs):.2f}"
        lines.append(f"| {task} | {D} | {model} | {1e3 * s['mean']:.2f} ± {1e3 * s['std_runs']:.2f} | {d} | "
                     f"{100 * unr:.1f} % | {ts:.1f} | {ep:.0f} |")
    return lines + ["", f"![{spec.name}]({png.name})", ""]
