"""The markdown of each experiment's report (below the shared heading) and the summary it is
made from."""

from __future__ import annotations

import numpy as np

__all__ = ["summary", "score_table", "robot_table", "nonlinear_table"]


def summary(rows) -> dict:
    """(task, model, arch, n_demos) -> mean, median and std over contexts (pooled), the std over
    dataset seeds of the seed means (initialisations averaged inside a seed) and the mean std
    over initialisations inside a seed (``std_inits``, 0 with one), in m; ``ik_misses``: the
    executions with a waypoint missed by more than :data:`~.controls.UNREACHABLE_M` (of
    ``contexts``; rows without an IK error count as none); ``position_mean`` where the rows carry
    the eight's position-aware score."""
    from .controls import UNREACHABLE_M

    groups: dict[tuple, dict[int, dict[int, list]]] = {}
    misses: dict[tuple, int] = {}
    pos: dict[tuple, list] = {}
    for r in rows:
        key = (r["task"], r["model"], r["arch"], r["n_demos"])
        seed = int(r.get("dataset_seed", r["run"]))
        groups.setdefault(key, {}).setdefault(seed, {}).setdefault(int(r.get("init") or 0), []).append(r["score_m"])
        e = r.get("max_ik_error_m")
        misses[key] = misses.get(key, 0) + int(e not in (None, "") and float(e) > UNREACHABLE_M)
        if r.get("position_m") not in (None, ""):
            pos.setdefault(key, []).append(float(r["position_m"]))
    out = {}
    for key, seeds in groups.items():
        allv = np.concatenate([np.asarray(v) for inits in seeds.values() for v in inits.values()])
        seed_means = np.array([np.mean([np.mean(v) for v in inits.values()]) for inits in seeds.values()])
        within = [np.std([np.mean(v) for v in inits.values()]) for inits in seeds.values()]
        out[key] = {"mean": float(allv.mean()), "median": float(np.median(allv)), "std_contexts": float(allv.std()),
                    "std_seeds": float(seed_means.std()), "std_inits": float(np.mean(within)),
                    "seeds": len(seeds), "runs": sum(len(i) for i in seeds.values()), "contexts": int(allv.size),
                    "ik_misses": misses[key]}
        if key in pos:
            out[key]["position_mean"] = float(np.mean(pos[key]))
    return out


def score_table(spec, rows, summ, budget, png, shots, cache=None) -> list[str]:
    """The paper's experiments: a row per (task, model, arch, D), the figures, how it is scored."""
    from .controls import UNREACHABLE_M

    has_pos = any("position_mean" in v for v in summ.values())
    lines = ["| task | model | arch | D | mean (mm) | median (mm) | " + ("position score (mm) | " if has_pos else "") +
             "std over contexts (mm) | std over seeds (mm) | std over inits (mm) | seeds × inits | IK misses |",
             "|---|---|---|---|---|---|" + ("---|" if has_pos else "") + "---|---|---|---|---|"]
    for k in sorted(summ, key=lambda k: (k[0], k[3], summ[k]["mean"])):
        s = summ[k]
        miss = "–" if k[1].startswith("human") else f"{s['ik_misses']} / {s['contexts']}"
        p = (f"{1e3 * s['position_mean']:.2f} | " if "position_mean" in s else "– | ") if has_pos else ""
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {1e3 * s['mean']:.2f} | {1e3 * s['median']:.2f} | {p}"
                     f"{1e3 * s['std_contexts']:.2f} | {1e3 * s['std_seeds']:.2f} | {1e3 * s['std_inits']:.2f} | "
                     f"{s['seeds']} × {s['runs'] // max(1, s['seeds'])} | {miss} |")
    lines += ["", f"IK misses: executions (of all contexts × runs) with a waypoint the IK missed by more than "
              f"{1e3 * UNREACHABLE_M:g} mm. Spreads: the std over dataset seeds of each seed's mean (initialisations "
              "averaged inside a seed) and the mean std over initialisations inside a seed (0 with one)."]
    if has_pos:
        lines += ["", "Eight: the paper's score compares the executed eight's displacement from its own start with "
                  "the training demonstrations' mean displacement, so it cannot see where the eight is drawn; "
                  "*position score* is the keyframe Fréchet distance to the held-out demonstration in the robot "
                  "frame. The ideal curve's row is called `reference`: under the paper's score it is no floor "
                  "(a model can match the demonstrations' mean displacement better than the ideal eight)."]
    if any("(recorded start)" in k[1] for k in summ):
        lines += ["", "`<model> (recorded start)`: trained and tested with the authors' context, whose start is "
                  "each demonstration's recorded first keyframe (for a test context, the held-out "
                  "demonstration's), beside the nominal start the demonstration was asked for."]
    return lines + ["", f"![{spec.name}]({png.name})", ""] + (
        [f"![{spec.name}: executed]({shots.name})", ""] if shots else []) + [
        "Scores: the authors' metrics (`tdcr_torch/evaluation/metrics.py`); eight: Fréchet of the executed "
        "tips' displacement to the training demonstrations' mean displacement in the reference frame; double "
        "sphere and anatomy: Fréchet of the executed tips to the held-out demonstration's keyframes. The "
        "original picked the best of ten training runs on the test set; here every run is reported."]


def nonlinear_table(spec, rows, summ, budget, png, shots, cache=None) -> list[str]:
    """The ablation line: the gate (the ideal keyframes' affine residual against the
    demonstrations' own spread, per dataset seed), the scores, and which model learns it."""
    from ...evaluation.metrics import nonlinearity
    from .data import dataset

    gate = []
    if cache is not None:
        for seed in range(budget.seeds):
            task, train, _ = dataset(spec.tasks[0], seed, budget, cache)
            gate.append(nonlinearity(task, train.contexts, train.keyframes))
    lines = []
    if gate:
        res = np.array([g["affine_residual_m"] for g in gate])
        spr = np.array([g["demo_spread_m"] for g in gate])
        rat = res / spr
        lines += ["The gate: on each dataset seed's training contexts, the ideal curve's keyframes fitted by an "
                  "affine map of κ (minimum-norm least squares) leave an RMS residual of "
                  f"**{1e3 * res.mean():.1f} mm** (min {1e3 * res.min():.1f}), against the demonstrations' own spread "
                  f"(RMS distance of their keyframes to the ideal ones) of **{1e3 * spr.mean():.1f} mm** "
                  f"(max {1e3 * spr.max():.1f}): a ratio of **{rat.mean():.1f}** (min {rat.min():.1f}; the target "
                  f"is ≥ 3) over {len(gate)} seeds (`evaluation/metrics.nonlinearity`).", ""]
    lines += ["Which model learns it: the paired per-seed differences to the unpenalized affine fit "
              "(`linear_ols`) and to the network, 95 % intervals over the dataset seeds, are in "
              "[README.md](README.md)'s claims.", ""]
    return lines + score_table(spec, rows, summ, budget, png, shots)[:-1] + [
        "Score: the keyframe Fréchet distance of the executed tips to the held-out demonstration's keyframes "
        "(robot frame); `oracle`: the ideal line's keyframes executed (a floor)."]


def robot_table(spec, rows, summ, budget, png, shots, cache=None) -> list[str]:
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
    lines += ["| task | D | variant | score (mm) | median (mm) | Δ vs tip-only (mm, paired) | unreachable waypoints | "
              "IK misses | train time (s) | best epoch (mean over runs) |", "|---|---|---|---|---|---|---|---|---|---|"]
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
        lines.append(f"| {task} | {D} | {model} | {1e3 * s['mean']:.2f} ± {1e3 * s['std_seeds']:.2f} | "
                     f"{1e3 * s['median']:.2f} | {d} | {100 * unr:.1f} % | {s['ik_misses']} / {s['contexts']} | "
                     f"{ts:.1f} | {ep:.0f} |")
    return lines + ["", f"![{spec.name}]({png.name})", ""]
