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


def _motion_lines(tasks, rows, title: str = "**The whole motion** (issue 19)") -> list[str]:
    """The paper experiments' motion table: per task (in the order of ``tasks``), D, model and
    architecture, over the rows executed as the planner's continuous motion (the spec's
    ``motion_seeds`` dataset seeds), the waypoint score and the motion's readings
    (:func:`~tdcr_torch.evaluation.metrics.motion_metrics`); rows as written (numbers or their
    CSV strings)."""
    from ...tasks.clearance import PENETRATION_LIMIT

    have = [r for r in rows if r.get("motion_frechet_to_demo_m") not in (None, "")]
    if not have:
        return []
    seeds = sorted({int(r["dataset_seed"]) for r in have})
    lines = ["", f"{title}, on the runs of dataset seed{'s' if len(seeds) > 1 else ''} "
             f"{', '.join(map(str, seeds))} (every model's test contexts): each execution's waypoints also run as "
             "the planner runs them, a continuous motion from the first waypoint's configuration "
             "(`planning/motion.execute_motion`: 1 mm steps on the tissue's surface, the clearance term on, the "
             "candidate starts where the body touches or the motion lags). Per model: the waypoint score of the "
             "same rows (mean), the motion's discrete Fréchet to the held-out demonstration's whole recorded "
             "path (both resampled to 200 points by arc length; mean, and its mean excess over the waypoint "
             "score), the largest distance of the executed tip from the surface, the body's largest "
             f"penetration (centerline; tube of the spec's collision radius), the plans with the centerline "
             f"deeper than {1e3 * PENETRATION_LIMIT:g} mm and the share of their steps, the largest tip step; "
             "mm unless marked.", "",
             "| task | D | model | arch | contexts | waypoint score | motion Fréchet | excess | off the surface (max) | "
             "body, centerline (max) | body, tube (max) | plans > 0.5 mm | steps > 0.5 mm (%) | tip step (max) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list] = {}
    for r in have:
        groups.setdefault((r["task"], int(r["n_demos"]), r["model"], r.get("arch") or ""), []).append(r)
    order = sorted(groups, key=lambda g: (tasks.index(g[0]) if g[0] in tasks else len(tasks), g[1],
                                          np.mean([float(x["score_m"]) for x in groups[g]])))
    for g in order:
        v = groups[g]
        col = lambda k: np.array([float(x[k]) for x in v])  # noqa: E731
        sc, fr = col("score_m"), col("motion_frechet_to_demo_m")
        pen = col("body_penetration_m")
        lines.append(f"| {g[0]} | {g[1]} | {g[2]} | {g[3] or '–'} | {len(v)} | {1e3 * sc.mean():.2f} | {1e3 * fr.mean():.2f} | "
                     f"{1e3 * (fr - sc).mean():+.2f} | {1e3 * col('motion_off_surface_m').max():.2f} | "
                     f"{1e3 * pen.max():.2f} | {1e3 * col('body_penetration_tube_m').max():.2f} | "
                     f"{int((pen > PENETRATION_LIMIT).sum())} | {100 * col('motion_share_penetrating').mean():.2f} | "
                     f"{1e3 * col('motion_max_tip_step_m').max():.2f} |")
    return lines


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
    lines += _motion_lines(spec.tasks, rows)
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


#: the motion report's readings: (row key, heading, per-context reduction over a seed's contexts)
_MOTION_READINGS = (
    ("score_m", "waypoint score (mm)", "mean"),
    ("motion_frechet_to_demo_m", "motion Fréchet to the demonstration (mm)", "mean"),
    ("motion_off_surface_m", "largest distance off the surface (mm)", "max"),
    ("body_penetration_m", "body penetration, centerline (mm)", "max"),
    ("body_penetration_tube_m", "body penetration, tube (mm)", "max"),
    ("motion_share_penetrating", "motion with the body > 0.5 mm in the tissue (%)", "mean"),
    ("motion_max_tip_step_m", "largest tip step (mm)", "max"),
)


def motion_table(spec, rows, summ, budget, png, shots, cache=None) -> list[str]:
    """The motion experiment: per task and reading, each variant's value (per dataset seed the
    mean or the largest over the test contexts, then mean ± std over seeds) and the paired
    per-seed difference of ``mlp_motion`` to ``mlp_tip`` with its 95 % interval and verdict
    (lower is better for every reading)."""
    from ...tasks.clearance import PENETRATION_LIMIT
    from .controls import variant_settings
    from .stats import paired, verdict

    cfg = {t: variant_settings(t, "mlp_motion") for t in spec.tasks}
    lines = [
        "The trajectory network (2×128, standardized, Adam, full batch, "
        f"{budget.project_epochs} epochs) on the tip MSE alone (`mlp_tip`) and with the whole motion's "
        "and the body's terms of `tdcr_torch/training/robot_loss.py` (`mlp_motion`: + λ_motion L_motion + "
        "λ_body L_body, through the differentiable IK and FK), the settings of `configs/<task>/mlp_motion.yaml` (" +
        "; ".join(f"{t}: λ_motion = {c['lambda_motion']:g}, λ_body = {c['lambda_body']:g}, "
                  f"{c['motion_points']} points per segment" for t, c in cfg.items()) +
        "; the weights set a priori, not tuned). Each run trains on the first 4/5 of its D demonstrations and "
        "keeps the epoch with the lowest tip MSE on the last 1/5 (every 20 epochs), the same rule for both "
        "variants. Every test context's waypoints are executed as the planner does: the waypoints by IK from "
        "rest (the paper's score), and the whole path as the continuous motion of "
        "`planning/motion.execute_motion` (1 mm steps on the tissue's surface, the clearance term on) from "
        "the first waypoint's configuration. Readings per context (`evaluation/metrics.motion_metrics`): "
        "the motion's discrete Fréchet to the held-out demonstration's whole recorded path (both resampled "
        "to 200 points by arc length), the largest distance of the executed tip from the surface, the body's "
        f"largest penetration (centerline; tube of the spec's collision radius), the share of steps with "
        f"the centerline deeper than {1e3 * PENETRATION_LIMIT:g} mm, the largest tip step. Per dataset seed "
        "the mean (score, Fréchet, share) or the largest (the others) over its test contexts; Δ: a variant "
        "− `mlp_tip` on the same seed and contexts, 95 % Student-t interval over the seeds; `holds`: the "
        "interval lies below 0 (the variant better), `does not hold`: above 0. `mlp_tip_m33`: the tip-only "
        "network predicting 33 waypoints (the demonstrations' keyframes at 33 points, every 4th one of the "
        "task's 9; the double sphere's 5 → 33, every 8th), its waypoint score read at those, its motion "
        "through all 33: how much of the motion's error at the paper's M is the waypoints' spacing.", ""]
    for task in spec.tasks:
        Ds = sorted({int(r["n_demos"]) for r in rows if r["task"] == task})
        for D in Ds:
            per: dict[str, dict[int, list]] = {}
            for r in rows:
                if r["task"] == task and int(r["n_demos"]) == D:
                    per.setdefault(r["model"], {}).setdefault(int(r["dataset_seed"]), []).append(r)
            if not per:
                continue
            n_ctx = max(len(v) for m in per.values() for v in m.values())
            base, others = spec.models[0], spec.models[1:]
            lines += [f"**{task}**, D = {D} ({len(next(iter(per.values())))} seeds × {n_ctx} test contexts)", "",
                      "| reading | " + " | ".join(spec.models) + " | " +
                      " | ".join(f"Δ {o} − {base} [95 %], verdict" for o in others) + " |",
                      "|---|" + "---|" * (len(spec.models) + len(others))]
            for key, head, red in _MOTION_READINGS:
                scale = 100.0 if key == "motion_share_penetrating" else 1e3
                vals = {}
                for m in spec.models:
                    vals[m] = {s: float((np.mean if red == "mean" else np.max)([x[key] for x in v]))
                               for s, v in per.get(m, {}).items() if all(key in x for x in v)}
                cells = [(f"{scale * np.mean(list(v.values())):.2f} ± {scale * np.std(list(v.values())):.2f}"
                          if v else "–") for v in vals.values()]
                for o in others:
                    a, b = vals.get(o, {}), vals.get(base, {})
                    if set(a) & set(b):
                        p = paired(a, b)
                        cells.append(f"{p.text(scale, '').replace('  ', ' ').strip()}, {verdict([p], below=True)}")
                    else:
                        cells.append("–")
                lines.append(f"| {head} | " + " | ".join(cells) + " |")
            fit = []
            for m in spec.models:  # per run (seed): the selected epoch's validation tip RMS and the training time
                runs = [v[0] for v in per.get(m, {}).values()]
                if runs and all("val_tip_mse" in x for x in runs):
                    rms = [1e3 * float(x["val_tip_mse"]) ** 0.5 for x in runs]
                    fit.append(f"{m} {np.mean(rms):.2f} ± {np.std(rms):.2f} mm at epoch "
                               f"{np.mean([float(x['best_epoch']) for x in runs]):.0f}, "
                               f"{np.mean([float(x['train_s']) for x in runs]):.0f} s")
            if fit:
                lines += ["", "Validation tip RMS at the selected epoch, that epoch and the training time (mean over "
                          "seeds): " + "; ".join(fit) + "."]
            pen = {m: sum(int(x["body_penetration_m"] > PENETRATION_LIMIT) for v in per.get(m, {}).values() for x in v)
                   for m in spec.models}
            tot = {m: sum(len(v) for v in per.get(m, {}).values()) for m in spec.models}
            lines += ["", "Plans whose body enters the tissue by more than 0.5 mm: " +
                      ", ".join(f"{m} {pen[m]} of {tot[m]}" for m in spec.models) + ".", ""]
    return lines + [f"![{spec.name}]({png.name})", ""]
