"""``tdcr experiments table1|fig3|fig5|all [--quick]``: the paper's experiments on the persona
demonstrations, scored by the authors' metrics (:mod:`tdcr_torch.evaluation.metrics`), with
controls, several runs, and reports (CSV, PNG, markdown, per-context JSON) in ``reports/``.

* **table1**: trajectory networks 2×16 … 3×128 on the eight, D = 50, fresh test contexts, with
  the authors' recipe (Adam 0.01, batch 32, 3000 epochs, raw contexts) and this project's
  (standardized contexts and waypoints, Adam 0.003, full batch, 400 epochs: the shipped config).
* **fig3**: ridge, kernel ridge and the network against D ∈ {10, 20, 30, 40, 50} (nested subsets of
  one pool of training demonstrations), with the human band.
* **fig5**: the models on the double sphere and the anatomy (D = 20).

Controls in every table: ``oracle`` (the ideal curve's keyframes, executed) and ``linear_ols``
(unpenalized affine least squares), and ``gmr`` (Gaussian mixture regression of the waypoints on
the context, the ``gmr`` package of the ``experiments`` extra; components chosen by 5-fold
cross-validation on the training demonstrations; skipped with a note where not installed).
Closed-form models see all D demonstrations (ridge α = 0.01, kernel ridge γ = 10, α = 0.01, the
authors' values; nothing is selected on test contexts). Runs: every cell has one run per dataset
seed (a fresh protocol each), and the networks two initialisations per seed; within a seed every
model meets the same test contexts.

The networks are trained here by a plain Adam loop on the same model class and loss as the
Lightning loop (the MSE of the waypoints): the experiments fit a few hundred small networks, for
which Lightning's per-step overhead would triple the wall time.
"""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from ..demos import generate, load_dataset
from ..evaluation.metrics import (eight_scores, execute_from_rest, keyframe_scores, oracle_keyframes,
                                  reference_displacement)
from ..models import LinearRidge, RBFKernelRidge, TrajectoryNetwork
from ..robot import TendonRobot
from ..tasks import load_task
from ..utils.io import write_bytes_atomic, write_json_atomic, write_text_atomic

__all__ = ["run_experiment", "EXPERIMENTS", "ARCHS"]

EXPERIMENTS = ("table1", "fig3", "fig5")
ARCHS = ((2, 16), (2, 32), (2, 64), (2, 128), (3, 32), (3, 64), (3, 128))


@dataclass(frozen=True)
class Budget:
    seeds: int
    inits: int
    authors_epochs: int
    project_epochs: int
    d_grid: tuple[int, ...]
    n_train: dict
    n_test: dict
    archs: tuple


FULL = Budget(5, 2, 3000, 400, (10, 20, 30, 40, 50), {"eight": 50, "double_sphere": 20, "pleural": 20},
              {"eight": 50, "double_sphere": 10, "pleural": 10}, ARCHS)
QUICK = Budget(2, 1, 150, 60, (10, 20), {"eight": 20, "double_sphere": 12, "pleural": 12},
               {"eight": 8, "double_sphere": 4, "pleural": 4}, ((2, 16), (2, 128)))


# ---------------------------------------------------------------------- data
@dataclass
class Split:
    contexts: torch.Tensor  # (n, k)
    keyframes: torch.Tensor  # (n, M, 3)


def _dataset(task_name: str, seed: int, budget: Budget, cache: Path, progress: bool) -> tuple[Any, Split, Split]:
    task = load_task(task_name)
    out = cache / f"{task_name}_seed{seed}_{budget.n_train[task_name]}_{budget.n_test[task_name]}"
    ds = load_dataset(out) if (out / "dataset.json").exists() else None
    have = (len(ds.split("train")), len(ds.split("test"))) if ds else (0, 0)
    if have[0] < budget.n_train[task_name]:
        generate(task, n=budget.n_train[task_name] - have[0], seed=seed, out=out, split="train", progress=progress)
    if have[1] < budget.n_test[task_name]:
        generate(task, n=budget.n_test[task_name] - have[1], seed=seed, out=out, split="test", progress=progress)
    ds = load_dataset(out)
    M = task.protocol.keyframes
    tr = [d for d in ds.split("train")][: budget.n_train[task_name]]
    te = [d for d in ds.split("test")][: budget.n_test[task_name]]
    return (task, Split(torch.stack([d.context for d in tr]), torch.stack([d.keyframes(M) for d in tr])),
            Split(torch.stack([d.context for d in te]), torch.stack([d.keyframes(M) for d in te])))


# ---------------------------------------------------------------------- models and controls
def _train_network(K, T, depth, width, recipe: str, seed: int, budget: Budget):
    torch.manual_seed(seed)
    net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=depth, width=width, standardize=(recipe == "project"))
    net.set_scaling(K, T)
    Kf, Tf = K.float(), T.float()
    if recipe == "authors":
        opt, epochs, batch = torch.optim.Adam(net.parameters(), lr=0.01), budget.authors_epochs, 32
    else:
        opt, epochs, batch = torch.optim.Adam(net.parameters(), lr=0.003), budget.project_epochs, len(K)
    g = torch.Generator().manual_seed(seed)
    n = len(K)
    for _ in range(epochs):
        perm = torch.randperm(n, generator=g) if batch < n else torch.arange(n)
        for i in range(0, n, batch):
            idx = perm[i:i + batch]
            opt.zero_grad(set_to_none=True)
            loss = torch.nn.functional.mse_loss(net(Kf[idx]), Tf[idx])
            loss.backward()
            opt.step()
    net.eval()
    return lambda k: net(k.float()).detach().double()


def _gmr(K, T, seed: int):
    """Gaussian mixture regression of the waypoints (PCA-reduced) on the context, the number of
    components (1–3) by 5-fold cross-validation on the training set; ``None`` without ``gmr``."""
    try:
        from gmr import GMM
    except ImportError:
        return None
    var = K.std(0) > 0
    X = K[:, var].numpy()
    Y = T.reshape(len(T), -1).numpy()
    xm, xs = X.mean(0), X.std(0)
    ym = Y.mean(0)
    U, S, Vt = np.linalg.svd(Y - ym, full_matrices=False)
    r = int(max(1, min(4, len(K) - 3, (np.cumsum(S ** 2) / (S ** 2).sum() < 0.999).sum() + 1)))
    basis = Vt[:r]
    Z = (Y - ym) @ basis.T
    zs = Z.std(0) + 1e-12

    def fit(Xi, Zi, c):
        g = GMM(n_components=c, random_state=seed)
        g.from_samples(np.hstack(((Xi - xm) / xs, Zi / zs)), oracle_approximating_shrinkage=True)
        return g

    def pred(g, Xi):
        return g.predict(np.arange(X.shape[1]), (Xi - xm) / xs) * zs

    folds = np.array_split(np.random.default_rng(seed).permutation(len(X)), min(5, len(X)))
    best, best_err = 1, math.inf
    for c in (1, 2, 3):
        if len(X) < 4 * c:
            break
        err = 0.0
        try:
            for f in folds:
                tr = np.setdiff1d(np.arange(len(X)), f)
                err += float(((pred(fit(X[tr], Z[tr], c), X[f]) - Z[f]) ** 2).sum())
        except (np.linalg.LinAlgError, ValueError):
            continue
        if err < best_err:
            best, best_err = c, err
    g = fit(X, Z, best)
    M = T.shape[1]

    def predict(k):
        z = pred(g, k[:, var].numpy())
        return torch.from_numpy(z @ basis + ym).reshape(len(k), M, 3)
    predict.components = best
    return predict


def _models(names, K, T, seed: int, inits: int, budget: Budget, archs=((2, 128),)):
    """``(model, arch, init, predict)`` for each requested model and its runs."""
    out = []
    k, M = K.shape[1], T.shape[1]
    for name in names:
        if name == "ridge":
            m = LinearRidge(k, M, alpha=0.01).double().fit(K, T)
            out.append((name, "", 0, lambda x, m=m: m(x).detach().double()))
        elif name == "linear_ols":
            m = LinearRidge(k, M, alpha=0.0).double().fit(K, T)
            out.append((name, "", 0, lambda x, m=m: m(x).detach().double()))
        elif name == "kernel_ridge":
            m = RBFKernelRidge(k, M, alpha=0.01, gamma=10.0).double().fit(K, T)
            out.append((name, "", 0, lambda x, m=m: m(x).detach().double()))
        elif name == "gmr":
            p = _gmr(K, T, seed)
            if p is not None:
                out.append((name, "", 0, p))
        elif name.startswith("mlp_"):
            recipe = name[4:]
            for depth, width in archs:
                for i in range(inits):
                    out.append((name, f"{depth}x{width}", i,
                                _train_network(K, T, depth, width, recipe, 1000 * seed + i, budget)))
    return out


# ---------------------------------------------------------------------- scoring
def _score(task, robot, test: Split, train: Split, W: torch.Tensor):
    q, E, err = execute_from_rest(robot, W)
    if task.name == "eight":
        s = eight_scores(task, test.contexts, E, reference_displacement(task, train.contexts, train.keyframes))
    else:
        s = keyframe_scores(E, test.keyframes)
    return s, E, err


def _cells(exp: str, budget: Budget, cache: Path, progress: bool):
    """Yields result rows (dicts) of an experiment."""
    tasks = ["eight"] if exp in ("table1", "fig3") else ["double_sphere", "pleural"]
    for task_name in tasks:
        robot = None
        for seed in range(budget.seeds):
            task, train, test = _dataset(task_name, seed, budget, cache, progress)
            robot = robot or TendonRobot(task.robot)
            d_list = budget.d_grid if exp == "fig3" else (budget.n_train[task_name],)
            for D in d_list:
                tr = Split(train.contexts[:D], train.keyframes[:D])  # nested subsets of one pool
                if exp == "table1":
                    names, archs = ["mlp_authors", "mlp_project", "linear_ols", "gmr"], budget.archs
                else:
                    names, archs = ["ridge", "kernel_ridge", "mlp_authors", "mlp_project", "linear_ols", "gmr"], ((2, 128),)
                runs = _models(names, tr.contexts, tr.keyframes, seed, budget.inits, budget, archs)
                oracle = oracle_keyframes(task, test.contexts, task.protocol.keyframes)
                runs.append(("oracle", "", 0, lambda x, o=oracle: o))
                if task_name == "eight":  # the human band: the demonstrations scored the same way
                    dbar = reference_displacement(task, tr.contexts, tr.keyframes)
                    for split, s in (("train", eight_scores(task, tr.contexts, tr.keyframes, dbar)),
                                     ("held_out", eight_scores(task, test.contexts, test.keyframes, dbar))):
                        for i, v in enumerate(s.tolist()):
                            yield {"task": task_name, "model": f"human_{split}", "arch": "", "n_demos": D,
                                   "run": seed, "dataset_seed": seed, "init": 0, "context_index": i, "score_m": v}
                for name, arch, init, predict in runs:
                    W = predict(test.contexts)
                    s, E, err = _score(task, robot, test, tr, W)
                    for i in range(len(s)):
                        yield {"task": task_name, "model": name, "arch": arch, "n_demos": D,
                               "run": seed * max(1, budget.inits) + init, "dataset_seed": seed, "init": init,
                               "context_index": i, "score_m": float(s[i]), "max_ik_error_m": float(err[i].max()),
                               "executed": E[i].tolist()}


# ---------------------------------------------------------------------- reports
def _summary(rows):
    """(task, model, arch, n_demos) -> mean and std over contexts (pooled) and of the run means."""
    groups: dict[tuple, dict[int, list]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["model"], r["arch"], r["n_demos"]), {}).setdefault(r["run"], []).append(
            r["score_m"])
    out = {}
    for key, runs in groups.items():
        allv = np.concatenate([np.asarray(v) for v in runs.values()])
        means = np.array([np.mean(v) for v in runs.values()])
        out[key] = {"mean": float(allv.mean()), "std_contexts": float(allv.std()), "std_runs": float(means.std()),
                    "runs": len(runs), "contexts": int(allv.size)}
    return out


def _plot(exp, summ, path):
    from ..evaluation.plots import _plt, save_figure

    plt = _plt()
    if exp == "fig3":
        fig, ax = plt.subplots(figsize=(7, 4.5))
        models = sorted({k[1] for k in summ})
        for m in models:
            ks = sorted((k for k in summ if k[1] == m), key=lambda k: k[3])
            x = [k[3] for k in ks]
            y = np.array([summ[k]["mean"] for k in ks]) * 1e3
            e = np.array([summ[k]["std_runs"] for k in ks]) * 1e3
            style = dict(ls="--") if m.startswith("human") or m in ("oracle", "linear_ols") else {}
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=m, **style)
        ax.set_xlabel("training demonstrations D")
        ax.set_ylabel("score (mm): the authors' eight metric")
        ax.legend(fontsize=7)
        ax.set_title("Fig. 3: error against the number of demonstrations (mean, ± std over runs)")
    else:
        tasks = sorted({k[0] for k in summ})
        fig, axes = plt.subplots(1, len(tasks), figsize=(7 * len(tasks), 4.5), squeeze=False)
        for ax, t in zip(axes[0], tasks):
            ks = sorted((k for k in summ if k[0] == t), key=lambda k: (k[1], k[2]))
            labels = [f"{k[1]} {k[2]}".strip() for k in ks]
            y = np.array([summ[k]["mean"] for k in ks]) * 1e3
            e = np.array([summ[k]["std_runs"] for k in ks]) * 1e3
            ax.barh(range(len(ks)), y, xerr=e, color="tab:blue", alpha=0.7)
            ax.set_yticks(range(len(ks)))
            ax.set_yticklabels(labels, fontsize=7)
            ax.invert_yaxis()
            ax.set_xlabel("score (mm)")
            ax.set_title(f"{t}: mean ± std over runs", fontsize=9)
        fig.suptitle("Table I" if exp == "table1" else "Fig. 5")
    fig.tight_layout()
    return save_figure(fig, path)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[2], timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_experiment(exp: str, out: str | Path = "reports", quick: bool = False, progress: bool = True,
                   cache: str | Path | None = None) -> dict[str, Any]:
    """Run one experiment (``table1``, ``fig3``, ``fig5``) and write ``out/<exp>.csv``, ``.png``,
    ``.md`` and ``<exp>_contexts.json``. Returns the summary."""
    if exp not in EXPERIMENTS:
        raise ValueError(f"experiment: expected one of {', '.join(EXPERIMENTS)}, got {exp!r}")
    budget = QUICK if quick else FULL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else out / ".data"
    t0 = time.perf_counter()
    rows = []
    bar = tqdm(desc=f"experiments {exp}", unit=" scores", file=sys.stderr, disable=not progress)
    for r in _cells(exp, budget, cache, progress=False):
        rows.append(r)
        bar.update()
    bar.close()
    wall = time.perf_counter() - t0
    cols = ["task", "model", "arch", "n_demos", "run", "dataset_seed", "init", "context_index", "score_m",
            "max_ik_error_m"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in cols})
    write_text_atomic(out / f"{exp}.csv", buf.getvalue())
    write_json_atomic(out / f"{exp}_contexts.json", [r for r in rows if "executed" in r])
    summ = _summary(rows)
    png = _plot(exp, summ, out / f"{exp}.png")
    lines = [f"# {exp} ({'quick' if quick else 'full'})", "",
             f"`tdcr experiments {exp}{' --quick' if quick else ''}` at commit {_commit()}, {wall:.0f} s wall time; "
             f"{budget.seeds} dataset seeds, {budget.inits} network initialisation(s) per seed.", "",
             "| task | model | arch | D | mean (mm) | std over contexts (mm) | std of run means (mm) | runs |",
             "|---|---|---|---|---|---|---|---|"]
    for k in sorted(summ, key=lambda k: (k[0], k[3], summ[k]["mean"])):
        s = summ[k]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {1e3 * s['mean']:.2f} | {1e3 * s['std_contexts']:.2f} | "
                     f"{1e3 * s['std_runs']:.2f} | {s['runs']} |")
    lines += ["", f"![{exp}]({png.name})", "",
              "Scores: the authors' metrics (`tdcr_torch/evaluation/metrics.py`); eight: Fréchet of the executed "
              "tips' displacement to the training demonstrations' mean displacement in the reference frame; double "
              "sphere and anatomy: Fréchet of the executed tips to the held-out demonstration's keyframes. The "
              "original picked the best of ten training runs on the test set; here every run is reported."]
    write_text_atomic(out / f"{exp}.md", "\n".join(lines) + "\n")
    return {"experiment": exp, "quick": quick, "seconds": wall, "rows": len(rows),
            "summary": {" / ".join(str(x) for x in k if x != ""): v for k, v in summ.items()}}
