"""The models of the experiments' cells and their controls: the closed-form model zoo (from
:data:`tdcr_torch.models.MODELS`), the trajectory networks under the authors' and this project's
recipes, the robot-trained variants, and Gaussian mixture regression."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ...models import MODELS, TrajectoryNetwork
from ...robot import TendonRobot
from ...training.loop import train_network
from .data import Split

__all__ = ["UNREACHABLE_M", "Run", "ZOO", "RECIPES", "ROBOT_VARIANTS", "paper_runs", "robot_runs", "gmr", "robot_settings"]

#: closed-form models and controls: name -> (registry kind, hyperparameters); the authors' values,
#: nothing selected on test contexts; ``linear_ols`` is the unpenalized affine fit
ZOO = {"ridge": ("ridge", {"alpha": 0.01}), "linear_ols": ("ridge", {"alpha": 0.0}),
       "kernel_ridge": ("kernel_ridge", {"alpha": 0.01, "gamma": 10.0})}


@dataclass(frozen=True)
class Recipe:
    """How a trajectory network is trained: Adam's rate, the batch (``None``: full batch), the
    budget field with the epochs, and whether contexts and waypoints are standardized."""

    lr: float
    batch: int | None
    epochs: str
    standardize: bool


#: ``mlp_<recipe>`` networks: the authors' Keras recipe and this project's (the shipped config)
RECIPES = {"authors": Recipe(0.01, 32, "authors_epochs", False), "project": Recipe(0.003, None, "project_epochs", True)}
UNREACHABLE_M = 1e-3  # an executed waypoint missed by more than this (m) is unreachable
#: the robot experiment's variants: (L_config on, L_exec on), weights from configs/<task>/mlp_robot.yaml
ROBOT_VARIANTS = {"mlp_tip": (False, False), "mlp_config": (True, False), "mlp_exec": (False, True),
                  "mlp_robot": (True, True)}


@dataclass
class Run:
    """One model of a cell: its name, architecture (``""`` for closed forms), initialisation index,
    predictor ``contexts (n, k) -> waypoints (n, M, 3)`` (float64) and training statistics."""

    model: str
    arch: str
    init: int
    predict: Callable
    stats: dict = field(default_factory=dict)


def _train_paper_network(K, T, depth, width, recipe: str, seed: int, budget) -> tuple:
    """Train one network (a worker-process job, one thread: the batches are tiny, and two such
    jobs run side by side on the two cores); returns ``(hparams, state_dict)``."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rc = RECIPES[recipe]
    net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=depth, width=width, standardize=rc.standardize)
    net.set_scaling(K, T)
    res = train_network(net, K.float(), T.float(), lr=rc.lr, epochs=getattr(budget, rc.epochs), batch_size=rc.batch,
                        seed=seed)
    return {"depth": depth, "width": width, "standardize": rc.standardize}, res.state


def _predictor(K, T, hp_state) -> Callable:
    hp, state = hp_state[:2]
    net = TrajectoryNetwork(K.shape[1], T.shape[1], **hp)
    net.load_state_dict(state)
    net.eval()
    return lambda k: net(k.float()).detach().double()


def robot_settings(task_name: str) -> dict:
    """``lambda_config``, ``lambda_exec``, ``ik`` and ``lr`` of the shipped
    ``configs/<task>/mlp_robot.yaml`` (the one place those values live)."""
    import yaml

    from ...utils.resources import shipped_config

    m = yaml.safe_load(shipped_config(f"{task_name}/mlp_robot").read_text())["model"]
    return {"lambda_config": float(m.get("lambda_config", 0.0)), "lambda_exec": float(m.get("lambda_exec", 0.0)),
            "ik": dict(m.get("ik") or {}), "lr": float(m.get("lr", 0.003))}


@functools.lru_cache(maxsize=None)
def _worker_robot(name: str):
    return TendonRobot(name)


def _train_robot_network(task_name: str, robot_name: str, train: Split, val: Split, variant: str, seed: int,
                         epochs: int) -> tuple:
    """One network of the ``robot`` experiment (a worker-process job, one thread): the project
    recipe (standardized, Adam, full batch) on the objective of
    :class:`~tdcr_torch.training.robot_loss.RobotObjective` with the variant's terms on, keeping
    the state with the lowest validation tip MSE (every 20 epochs and at the end). Returns
    ``(hparams, state_dict, stats)``."""
    from ...training.robot_loss import RobotObjective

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
    res = train_network(net, K, T, lr=cfg["lr"], epochs=epochs, seed=seed, objective=obj, q=train.q,
                        validation=(val.contexts, val.keyframes), validate_every=20)
    stats = {"train_s": res.train_s, "best_epoch": res.epoch, "val_tip_mse": res.val_tip_mse,
             **{f"final_{k}": v for k, v in res.terms.items()}}
    return {"depth": 2, "width": 128, "standardize": True}, res.state, stats


def _closed_form(name: str, K, T) -> Callable:
    kind, hp = ZOO[name]
    m = MODELS[kind](K.shape[1], T.shape[1], **hp).double().fit(K, T)
    return lambda x, m=m: m(x).detach().double()


def paper_runs(task, train: Split, D: int, seed: int, budget, pool, spec) -> list[Run]:
    """The models of a cell of the paper's experiments, trained on the first ``D`` training
    demonstrations: the closed forms of :data:`ZOO`, GMR (where ``gmr`` is installed) and the
    networks ``mlp_<recipe>`` (one per architecture of ``spec.archs(budget)`` and
    initialisation, trained in ``pool`` when given)."""
    tr = train.rows(0, D)
    K, T = tr.contexts, tr.keyframes
    out, jobs = [], []
    for name in spec.models:
        if name in ZOO:
            out.append(Run(name, "", 0, _closed_form(name, K, T)))
        elif name == "gmr":
            p = gmr(K, T, seed)
            if p is not None:
                out.append(Run(name, "", 0, p))
        else:  # mlp_<recipe>
            for depth, width in spec.archs(budget):
                for i in range(budget.inits):
                    args = (K, T, depth, width, name[len("mlp_"):], 1000 * seed + i, budget)
                    fut = pool.submit(_train_paper_network, *args) if pool is not None else None
                    jobs.append((name, f"{depth}x{width}", i, fut, args))
    for name, arch, i, fut, args in jobs:
        out.append(Run(name, arch, i, _predictor(K, T, fut.result() if fut is not None else _train_paper_network(*args))))
    return out


def robot_runs(task, train: Split, D: int, seed: int, budget, pool, spec) -> list[Run]:
    """The four variants of :data:`ROBOT_VARIANTS` on the first ``D`` training demonstrations:
    each trains on the first 4/5 and keeps the epoch with the lowest tip MSE on the last 1/5."""
    n_val = max(1, D // 5)
    tr, va = train.rows(0, D - n_val), train.rows(D - n_val, D)
    jobs = []
    for variant in spec.models:
        args = (task.name, task.robot, tr, va, variant, 1000 * seed, budget.project_epochs)
        jobs.append((variant, pool.submit(_train_robot_network, *args) if pool is not None else args))
    done = [(v, j.result() if pool is not None else _train_robot_network(*j)) for v, j in jobs]
    return [Run(v, "2x128", 0, _predictor(tr.contexts, tr.keyframes, r), r[2]) for v, r in done]


def gmr(K, T, seed: int):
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


