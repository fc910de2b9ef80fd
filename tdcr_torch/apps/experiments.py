"""``tdcr experiments table1|fig3|fig5|all [--quick]``: the paper's experiments on the persona
demonstrations, scored by the authors' metrics (:mod:`tdcr_torch.evaluation.metrics`), with
controls, several runs, and reports (CSV, PNG, markdown, per-context JSON) in ``reports/``.

* **table1**: trajectory networks 2×16 … 3×128 on the eight, D = 50, fresh test contexts, with
  the authors' recipe (Adam 0.01, batch 32, 3000 epochs, raw contexts) and this project's
  (standardized contexts and waypoints, Adam 0.003, full batch, 400 epochs: the shipped config).
* **fig3**: ridge, kernel ridge and the network against D ∈ {10, 20, 30, 40, 50} (nested subsets of
  one pool of training demonstrations), with the human band.
* **fig5**: the models on the double sphere and the anatomy (D = 20).
* **robot** (not one of the paper's; not in ``all``): the trajectory network trained on the tip
  MSE alone against the same network trained through the robot (issue 12): ``mlp_config``
  (+ L_config), ``mlp_exec`` (+ L_exec) and ``mlp_robot`` (both), with the λ's and IK settings of
  the shipped ``configs/<task>/mlp_robot.yaml``, on the three tasks at D ∈ {10, 20, 50}. Each
  run holds out the last fifth of its D demonstrations and keeps the epoch with the lowest
  validation tip MSE (checked every 20 epochs), the same rule for every variant; scored by the
  authors' metrics and the share of unreachable waypoints (executed IK error above 1 mm).

Controls in every table: ``oracle`` (the ideal curve's keyframes, executed) and ``linear_ols``
(unpenalized affine least squares), and ``gmr`` (Gaussian mixture regression of the waypoints on
the context, the ``gmr`` package of the ``experiments`` extra; components chosen by 5-fold
cross-validation on the training demonstrations; skipped with a note where not installed).
Closed-form models see all D demonstrations (ridge α = 0.01, kernel ridge γ = 10, α = 0.01, the
authors' values; nothing is selected on test contexts). Runs: every cell has one run per dataset
seed (a fresh protocol each), and the networks two initialisations per seed; within a seed every
model meets the same test contexts.

The networks are trained here by a plain Adam loop on the same model class and loss as the
Lightning loop (the MSE of the waypoints), two at a time in worker processes of one thread each:
the experiments fit a few hundred small networks, for which Lightning's per-step overhead would
triple the wall time. Every cell's waypoints are executed in one batched IK call.
"""

from __future__ import annotations

import csv
import functools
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
from ..evaluation.metrics import (dense_execution, eight_scores, execute_from_rest, keyframe_scores,
                                  oracle_keyframes, reference_displacement)
from ..models import LinearRidge, RBFKernelRidge, TrajectoryNetwork
from ..robot import TendonRobot
from ..tasks import load_task
from ..utils.io import write_text_atomic

__all__ = ["run_experiment", "EXPERIMENTS", "PAPER", "ARCHS", "robot_settings"]

EXPERIMENTS = ("table1", "fig3", "fig5", "robot")
PAPER = ("table1", "fig3", "fig5")  # what ``all`` runs
ROBOT_VARIANTS = {"mlp_tip": (False, False), "mlp_config": (True, False), "mlp_exec": (False, True),
                  "mlp_robot": (True, True)}  # (L_config on, L_exec on), weights from configs/<task>/mlp_robot.yaml
UNREACHABLE_M = 1e-3  # an executed waypoint missed by more than this is unreachable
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
ROBOT_FULL = Budget(5, 1, 0, 400, (10, 20, 50), {"eight": 50, "double_sphere": 50, "pleural": 50},
                    {"eight": 50, "double_sphere": 10, "pleural": 10}, ((2, 128),))
ROBOT_QUICK = Budget(2, 1, 0, 60, (10,), {"eight": 12, "double_sphere": 12, "pleural": 12},
                     {"eight": 4, "double_sphere": 4, "pleural": 4}, ((2, 128),))


# ---------------------------------------------------------------------- data
@dataclass
class Split:
    contexts: torch.Tensor  # (n, k)
    keyframes: torch.Tensor  # (n, M, 3)
    q: torch.Tensor | None = None  # (n, M, n_q): the recorded configurations at the keyframes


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
    rot = bool(ds.robot_spec().rotation)

    def split(demos):
        return Split(torch.stack([d.context for d in demos]), torch.stack([d.keyframes(M) for d in demos]),
                     torch.stack([d.keyframe_q(M, rot) for d in demos]))
    return task, split(tr), split(te)


# ---------------------------------------------------------------------- models and controls
def _train_network(K, T, depth, width, recipe: str, seed: int, budget: Budget) -> dict:
    """Train one network (a worker-process job); returns ``(hparams, state_dict)``. One thread: the
    batches are tiny, and two such jobs run side by side on the two cores."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=depth, width=width, standardize=(recipe == "project"))
    net.set_scaling(K, T)
    Kf, Tf = K.float(), T.float()
    if recipe == "authors":
        lr, epochs, batch = 0.01, budget.authors_epochs, 32
    else:
        lr, epochs, batch = 0.003, budget.project_epochs, len(K)
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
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
    return {"depth": depth, "width": width, "standardize": recipe == "project"}, net.state_dict()


def _network(K, T, hp_state) -> Callable:
    hp, state = hp_state[:2]
    net = TrajectoryNetwork(K.shape[1], T.shape[1], **hp)
    net.load_state_dict(state)
    net.eval()
    return lambda k: net(k.float()).detach().double()


def robot_settings(task_name: str) -> dict:
    """``lambda_config``, ``lambda_exec``, ``ik`` and ``lr`` of the shipped
    ``configs/<task>/mlp_robot.yaml`` (the one place those values live)."""
    import yaml

    from ..utils.resources import shipped_config

    m = yaml.safe_load(shipped_config(f"{task_name}/mlp_robot").read_text())["model"]
    return {"lambda_config": float(m.get("lambda_config", 0.0)), "lambda_exec": float(m.get("lambda_exec", 0.0)),
            "ik": dict(m.get("ik") or {}), "lr": float(m.get("lr", 0.003))}


@functools.lru_cache(maxsize=None)
def _worker_robot(name: str):
    return TendonRobot(name)


def _train_robot_network(task_name: str, robot_name: str, train: Split, val: Split, variant: str, seed: int,
                         epochs: int) -> dict:
    """One network of the ``robot`` experiment (a worker-process job, one thread): the project
    recipe (standardized, Adam, full batch) on the objective of
    :class:`~tdcr_torch.training.robot_loss.RobotObjective` with the variant's terms on, keeping
    the state with the lowest validation tip MSE (every 20 epochs and at the end). Returns
    ``(hparams, state_dict, stats)``."""
    from ..training.robot_loss import RobotObjective

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    cfg = robot_settings(task_name)
    on_c, on_e = ROBOT_VARIANTS[variant]
    lam_c, lam_e = (cfg["lambda_config"] if on_c else 0.0), (cfg["lambda_exec"] if on_e else 0.0)
    K, T = train.contexts, train.keyframes
    net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=2, width=128, standardize=True)
    net.set_scaling(K, T)
    robot = _worker_robot(robot_name) if (lam_c or lam_e) else None
    obj = RobotObjective(robot, lam_c, lam_e, cfg["ik"], train.q if robot is not None else None)
    opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"], fused=True)
    idx = torch.arange(len(K))
    best, best_state, best_epoch = math.inf, None, -1
    t0 = time.perf_counter()
    last = {}
    for epoch in range(epochs):
        opt.zero_grad(set_to_none=True)
        terms = obj(net(K), T, train.q, idx)
        terms["loss"].backward()
        opt.step()
        if (epoch + 1) % 20 == 0 or epoch + 1 == epochs:
            with torch.no_grad():
                v = float(((net(val.contexts) - val.keyframes) ** 2).mean())
            if v < best:
                best, best_epoch = v, epoch + 1
                best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
            last = {k: float(t.detach()) for k, t in terms.items()}
    stats = {"train_s": time.perf_counter() - t0, "best_epoch": best_epoch, "val_tip_mse": best,
             **{f"final_{k}": v for k, v in last.items()}}
    return {"depth": 2, "width": 128, "standardize": True}, best_state, stats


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


def _models(names, K, T, seed: int, inits: int, budget: Budget, archs=((2, 128),), pool=None):
    """``(model, arch, init, predict)`` for each requested model and its runs (the networks
    trained in ``pool``, a process pool, when given)."""
    out, jobs = [], []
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
            for depth, width in archs:
                for i in range(inits):
                    args = (K, T, depth, width, name[4:], 1000 * seed + i, budget)
                    fut = pool.submit(_train_network, *args) if pool is not None else None
                    jobs.append((name, f"{depth}x{width}", i, fut, args))
    for name, arch, i, fut, args in jobs:
        out.append((name, arch, i, _network(K, T, fut.result() if fut is not None else _train_network(*args))))
    return out


# ---------------------------------------------------------------------- scoring
def _score(task, robot, test: Split, train: Split, W: torch.Tensor):
    q, E, err = execute_from_rest(robot, W)
    if task.name == "eight":
        s = eight_scores(task, test.contexts, E, reference_displacement(task, train.contexts, train.keyframes))
    else:
        s = keyframe_scores(E, test.keyframes)
    return s, E, err, q


def _cells(exp: str, budget: Budget, cache: Path, progress: bool, figures: list | None = None, pool=None):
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
                runs = _models(names, tr.contexts, tr.keyframes, seed, budget.inits, budget, archs, pool)
                oracle = oracle_keyframes(task, test.contexts, task.protocol.keyframes)
                runs.append(("oracle", "", 0, lambda x, o=oracle: o))
                if task_name == "eight":  # the human band: the demonstrations scored the same way
                    dbar = reference_displacement(task, tr.contexts, tr.keyframes)
                    for split, s in (("train", eight_scores(task, tr.contexts, tr.keyframes, dbar)),
                                     ("held_out", eight_scores(task, test.contexts, test.keyframes, dbar))):
                        for i, v in enumerate(s.tolist()):
                            yield {"task": task_name, "model": f"human_{split}", "arch": "", "n_demos": D,
                                   "run": seed, "dataset_seed": seed, "init": 0, "context_index": i, "score_m": v}
                n = len(test.contexts)
                Wall = torch.cat([predict(test.contexts) for _, _, _, predict in runs])  # one batched execution
                s_all, E_all, err_all, q_all = _score(task, robot, Split(test.contexts.repeat(len(runs), 1),
                                                                         test.keyframes.repeat(len(runs), 1, 1)),
                                                      tr, Wall)
                for r_i, (name, arch, init, predict) in enumerate(runs):
                    sl = slice(r_i * n, (r_i + 1) * n)
                    s, E, err, q = s_all[sl], E_all[sl], err_all[sl], q_all[sl]
                    if (name, arch, init, seed, D) == ("mlp_project", "2x128", 0, 0, max(d_list)) and figures is not None:
                        ds = load_dataset(cache / f"{task_name}_seed{seed}_{budget.n_train[task_name]}_"
                                                  f"{budget.n_test[task_name]}")
                        dense = dense_execution(robot, task, test.contexts[:1], q[:1])["dense"][0]
                        figures.append({"task": task, "robot": robot, "context": test.contexts[0],
                                        "demo": ds.split("test")[0].tip, "q": q[0], "dense": dense,
                                        "label": f"{task_name}: network 2x128 (project recipe), D = {D}, "
                                                 f"score {1e3 * float(s[0]):.1f} mm"})
                    for i in range(len(s)):
                        yield {"task": task_name, "model": name, "arch": arch, "n_demos": D,
                               "run": seed * max(1, budget.inits) + init, "dataset_seed": seed, "init": init,
                               "context_index": i, "score_m": float(s[i]), "max_ik_error_m": float(err[i].max()),
                               "executed": E[i].tolist()}


def _robot_cells(budget: Budget, cache: Path, pool=None):
    """Rows of the ``robot`` experiment: the four variants per task, dataset seed and D."""
    for task_name in ("eight", "double_sphere", "pleural"):
        robot = None
        for seed in range(budget.seeds):
            task, train, test = _dataset(task_name, seed, budget, cache, progress=False)
            robot = robot or TendonRobot(task.robot)
            for D in budget.d_grid:
                n_val = max(1, D // 5)
                sl_tr, sl_va = slice(0, D - n_val), slice(D - n_val, D)
                tr = Split(train.contexts[sl_tr], train.keyframes[sl_tr], train.q[sl_tr])
                va = Split(train.contexts[sl_va], train.keyframes[sl_va], train.q[sl_va])
                jobs = []
                for variant in ROBOT_VARIANTS:
                    args = (task_name, task.robot, tr, va, variant, 1000 * seed, budget.project_epochs)
                    jobs.append((variant, pool.submit(_train_robot_network, *args) if pool is not None else args))
                done = [(v, j.result() if pool is not None else _train_robot_network(*j)) for v, j in jobs]
                W = torch.cat([_network(tr.contexts, tr.keyframes, r)(test.contexts) for _, r in done])
                n = len(test.contexts)
                full = Split(train.contexts[:D], train.keyframes[:D])  # d̄ of the eight: all D demonstrations
                sc, E, err, _ = _score(task, robot, Split(test.contexts.repeat(len(done), 1),
                                                          test.keyframes.repeat(len(done), 1, 1)), full, W)
                for r_i, (variant, (_, _, stats)) in enumerate(done):
                    sl = slice(r_i * n, (r_i + 1) * n)
                    for i in range(n):
                        e = err[sl][i]
                        yield {"task": task_name, "model": variant, "arch": "2x128", "n_demos": D, "run": seed,
                               "dataset_seed": seed, "init": 0, "context_index": i, "score_m": float(sc[sl][i]),
                               "max_ik_error_m": float(e.max()),
                               "unreachable_share": float((e > UNREACHABLE_M).double().mean()),
                               "train_s": stats["train_s"], "best_epoch": stats["best_epoch"],
                               "executed": E[sl][i].tolist()}


def _robot_report(rows, summ) -> list[str]:
    """Markdown lines of the ``robot`` experiment: scores, unreachable shares and the paired
    difference to the tip-only network (same dataset seed and test contexts)."""
    by: dict[tuple, dict[int, list]] = {}
    for r in rows:
        by.setdefault((r["task"], r["n_demos"], r["model"]), {}).setdefault(r["run"], []).append(r)
    lines = ["| task | D | variant | score (mm) | Δ vs tip-only (mm, paired) | unreachable waypoints | "
             "train time (s) | best epoch (mean over runs) |", "|---|---|---|---|---|---|---|---|"]
    for (task, D, model) in sorted(by, key=lambda k: (k[0], k[1], list(ROBOT_VARIANTS).index(k[2]))):
        runs = by[(task, D, model)]
        s = summ[(task, model, "2x128", D)]
        base = by.get((task, D, "mlp_tip"), {})
        diffs = [np.mean([x["score_m"] for x in runs[k]]) - np.mean([x["score_m"] for x in base[k]])
                 for k in runs if k in base]
        unr = np.mean([x["unreachable_share"] for v in runs.values() for x in v])
        ts = np.mean([v[0]["train_s"] for v in runs.values()])
        ep = np.mean([v[0]["best_epoch"] for v in runs.values()])
        d = "–" if model == "mlp_tip" else f"{1e3 * np.mean(diffs):+.2f} ± {1e3 * np.std(diffs):.2f}"
        lines.append(f"| {task} | {D} | {model} | {1e3 * s['mean']:.2f} ± {1e3 * s['std_runs']:.2f} | {d} | "
                     f"{100 * unr:.1f} % | {ts:.1f} | {ep:.0f} |")
    return lines


# ---------------------------------------------------------------------- reports
def _contexts_json(rows) -> str:
    """Per-context results (executed tips to 0.1 µm), one compact JSON object per line in a list."""
    keep = [{**r, "executed": [[round(v, 7) for v in p] for p in r["executed"]]} for r in rows if "executed" in r]
    return "[\n" + ",\n".join(json.dumps(r, separators=(",", ":")) for r in keep) + "\n]\n"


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
    if exp == "robot":
        tasks = sorted({k[0] for k in summ})
        fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4.2), squeeze=False)
        for ax, t in zip(axes[0], tasks):
            for m in ROBOT_VARIANTS:
                ks = sorted((k for k in summ if k[0] == t and k[1] == m), key=lambda k: k[3])
                if not ks:
                    continue
                ax.errorbar([k[3] for k in ks], [1e3 * summ[k]["mean"] for k in ks],
                            yerr=[1e3 * summ[k]["std_runs"] for k in ks], marker="o", capsize=3, label=m)
            ax.set_xlabel("training demonstrations D")
            ax.set_ylabel("score (mm)")
            ax.set_title(t, fontsize=9)
            ax.legend(fontsize=7)
        fig.suptitle("training through the robot: tip MSE alone vs + L_config / L_exec (mean ± std over runs)")
    elif exp == "fig3":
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
    budget = (ROBOT_QUICK if quick else ROBOT_FULL) if exp == "robot" else (QUICK if quick else FULL)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else out / ".data"
    t0 = time.perf_counter()
    rows = []
    bar = tqdm(desc=f"experiments {exp}", unit=" scores", file=sys.stderr, disable=not progress)
    figures: list = []
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        cells = _robot_cells(budget, cache, pool) if exp == "robot" else _cells(exp, budget, cache, progress=False,
                                                                                   figures=figures, pool=pool)
        for r in cells:
            rows.append(r)
            bar.update()
    bar.close()
    wall = time.perf_counter() - t0
    shots = None
    if figures:
        from ..evaluation.plots import plot_execution

        shots = plot_execution(figures, out / f"{exp}_execution.png",
                               title="executed on the robot: demonstration, executed curve, backbones")
    cols = ["task", "model", "arch", "n_demos", "run", "dataset_seed", "init", "context_index", "score_m",
            "max_ik_error_m"] + (["unreachable_share", "train_s", "best_epoch"] if exp == "robot" else [])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in cols})
    write_text_atomic(out / f"{exp}.csv", buf.getvalue())
    write_text_atomic(out / f"{exp}_contexts.json", _contexts_json(rows))
    summ = _summary(rows)
    png = _plot(exp, summ, out / f"{exp}.png")
    head = [f"# {exp} ({'quick' if quick else 'full'})", "",
            f"`tdcr experiments {exp}{' --quick' if quick else ''}` at commit {_commit()}, {wall:.0f} s wall time; "
            f"{budget.seeds} dataset seeds, {budget.inits} network initialisation(s) per seed.", ""]
    if exp == "robot":
        cfg = {t: robot_settings(t) for t in ("eight", "double_sphere", "pleural")}
        lines = head + [
            "The trajectory network (2×128, standardized, Adam, full batch, "
            f"{budget.project_epochs} epochs) on the tip MSE alone (`mlp_tip`) and with the robot terms of "
            "`tdcr_torch/training/robot_loss.py` (`mlp_config`: + λ_q L_config, `mlp_exec`: + λ_exec L_exec, "
            "`mlp_robot`: both), the λ's and IK settings of `configs/<task>/mlp_robot.yaml` (" +
            "; ".join(f"{t}: λ_q = {c['lambda_config']:g}, λ_exec = {c['lambda_exec']:g}" for t, c in cfg.items()) +
            "). Each run trains on the first 4/5 of its D demonstrations and keeps the epoch with the lowest "
            "tip MSE on the last 1/5 (every 20 epochs): selection on validation data only, the same rule for "
            "every variant. Scores: the authors' metrics; unreachable: executed IK error above "
            f"{1e3 * UNREACHABLE_M:g} mm; Δ: the variant's run mean minus the tip-only run mean on the same "
            "dataset seed and test contexts, mean ± std over the runs.", ""] + _robot_report(rows, summ) + [
            "", f"![{exp}]({png.name})", ""]
    else:
        lines = head + [
             "| task | model | arch | D | mean (mm) | std over contexts (mm) | std of run means (mm) | runs |",
             "|---|---|---|---|---|---|---|---|"]
        for k in sorted(summ, key=lambda k: (k[0], k[3], summ[k]["mean"])):
            s = summ[k]
            lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {1e3 * s['mean']:.2f} | {1e3 * s['std_contexts']:.2f} | "
                         f"{1e3 * s['std_runs']:.2f} | {s['runs']} |")
        lines += ["", f"![{exp}]({png.name})", ""] + ([f"![{exp}: executed]({shots.name})", ""] if shots else []) + [
                  "Scores: the authors' metrics (`tdcr_torch/evaluation/metrics.py`); eight: Fréchet of the executed "
                  "tips' displacement to the training demonstrations' mean displacement in the reference frame; double "
                  "sphere and anatomy: Fréchet of the executed tips to the held-out demonstration's keyframes. The "
                  "original picked the best of ten training runs on the test set; here every run is reported."]
    write_text_atomic(out / f"{exp}.md", "\n".join(lines) + "\n")
    return {"experiment": exp, "quick": quick, "seconds": wall, "rows": len(rows),
            "summary": {" / ".join(str(x) for x in k if x != ""): v for k, v in summ.items()}}


# ---------------------------------------------------------------------- claims
DEVIATIONS = [
    ("demonstrations", "one person at a haptic device", "scripted personas (careful / average / hasty, equal mix) "
     "with the movement model of `tdcr_torch/demos/human.py`", "no human recordings are shipped; the persona model and "
     "its sources are documented, and `tdcr teleop` is planned for real ones"),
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
    return _summary([{**r, "n_demos": int(r["n_demos"]), "run": int(r["run"]), "score_m": float(r["score_m"])}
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
