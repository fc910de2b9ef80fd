"""The main job (``tdcr pipeline``): the whole learn-and-execute pipeline on one task.

1. generate the paper protocol of scripted demonstrations (skipped if the dataset exists);
2. fit the three models in the one Lightning loop (ridge, RBF kernel ridge, trajectory network);
3. test each on the fresh test contexts: predicted and executed (IK on the robot) Fréchet;
4. plan for a new context with each model (waypoints, IK configurations, executed tip);
5. write ``report.md`` (table + human band) and ``pipeline.png`` (plans vs the ideal curve).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import torch

from ..utils.io import check_output_dir, write_json_atomic, write_text_atomic

__all__ = ["run_pipeline"]

MODELS = ("ridge", "kernel_ridge", "mlp")


def _log(msg: str) -> None:
    print(f"[pipeline] {msg}", file=sys.stderr, flush=True)


def model_config(task: str, model: str) -> Path:
    """The shipped config of ``model`` on ``task`` (``configs/<task>/<model>.yaml``): the one place
    where its hyperparameters and trainer settings live."""
    from ..utils.resources import shipped

    p = shipped(task, f"{model}.yaml")
    if p is None:
        raise ValueError(f"--model: no shipped config {task}/{model}.yaml (models: {', '.join(MODELS)})")
    return p


def run_pipeline(task_name: str = "eight", out: str | Path = "runs/pipeline", seed: int = 0) -> dict[str, Any]:
    from ..demos import generate, load_dataset
    from ..demos.generate import context_stream
    from ..evaluation import frechet
    from ..planning import load_planner
    from ..tasks import load_task, resample_polyline
    from ..evaluation.plots import plot_plans
    from ..training.cli import fit_and_test

    t0 = time.perf_counter()
    out = check_output_dir(out, "--out")
    task = load_task(task_name)
    data = out / "data" / task_name
    timings: dict[str, float] = {}
    t = time.perf_counter()
    if not (data / "dataset.json").exists() or len(load_dataset(data)) == 0:
        _log(f"1/5 generating the {task_name} protocol ({task.protocol.n_train} train + {task.protocol.n_test} test)")
        generate(task, seed=seed, out=data, protocol=True, progress=True)
    else:
        _log(f"1/5 using the existing dataset {data}")
    timings["demonstrations_s"] = time.perf_counter() - t
    ds = load_dataset(data)
    test = ds.split("test")
    human = task.metric().reference_spread(torch.stack([d.context for d in test]), [d.tip for d in test])

    results: dict[str, Any] = {}
    for i, name in enumerate(MODELS):
        _log(f"2-3/5 fitting and testing {name} ({i + 1}/3, configs/{task_name}/{name}.yaml)")
        t = time.perf_counter()
        ck, metrics = fit_and_test(model_config(task_name, name), data, out / "runs", f"{task_name}_{name}", seed=seed)
        results[name] = {"checkpoint": str(ck), **metrics, "fit_and_test_s": time.perf_counter() - t}

    _log("4/5 planning for a new context")
    g_ctx = context_stream(task, 1, seed + 12345, "test")[0]
    ideal = task.ideal_curve(g_ctx, 400)
    plans = {}
    for name, r in results.items():
        plan = load_planner(r["checkpoint"]).plan(g_ctx)
        plan.save(out / f"plan_{name}.json")
        plans[name] = plan
        r["new_context_frechet_to_ideal_m"] = float(frechet(plan.executed, resample_polyline(ideal, len(plan.executed))))
        r["new_context_max_ik_error_m"] = float(plan.ik_error.max())

    _log("5/5 writing the report and figure")
    names = task.context_dict(g_ctx)
    title = f"{task_name}: plans for a new context\n" + ", ".join(
        f"{k}={[round(x, 3) for x in v] if isinstance(v, list) else round(v, 3)}" for k, v in names.items()
        if k != "bias")
    fig_path = plot_plans(ideal.numpy(), plans, title, out / "pipeline.png")

    from ..training import DemoDataModule

    n_val = DemoDataModule(str(data)).task_info.n_val
    lines = [f"# tdcr pipeline: {task_name}", "",
             f"Demonstrations: {len(ds.split('train'))} train (of which {n_val} held out for validation, "
             f"used for checkpoint selection), {len(test)} fresh test contexts, from `{data}`.", "",
             "| model | test Fréchet, predicted (m) | test Fréchet, executed (m) | max IK error (m) | fit + test (s) |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['test/frechet']:.4f} | {r['test/executed_frechet']:.4f} | "
                     f"{r['test/ik_error']:.1e} | {r['fit_and_test_s']:.1f} |")
    if human is not None:
        lines += ["", f"Human band (paper's reference-curve score on the test demonstrations): "
                      f"{human.mean:.4f} ± {human.std:.4f} m."]
    lines += ["", f"![plans]({fig_path.name})", "",
              "Fréchet: discrete Fréchet distance between the M predicted (or executed) waypoints and the "
              "demonstration's M arc-length keyframes, averaged over the test demonstrations."]
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    summary = {"task": task_name, "out": str(out), "report": str(out / "report.md"), "figure": str(fig_path),
               "models": results, "new_context": g_ctx.tolist(),
               "human_band_m": None if human is None else {"mean": human.mean, "std": human.std},
               "timings": {**timings, "total_s": time.perf_counter() - t0}}
    write_json_atomic(out / "summary.json", summary)
    return summary
