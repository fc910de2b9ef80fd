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

__all__ = ["UNREACHABLE_M", "Run", "ZOO", "RECIPES", "ROBOT_VARIANTS", "paper_runs", "robot_runs", "gmr", "robot_settings",
           "NetworkJobs"]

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
#: the ``motion`` experiment's variants: the tip MSE alone, and with L_motion and L_body
#: (``configs/<task>/mlp_motion.yaml``)
MOTION_VARIANTS = {"mlp_tip": False, "mlp_motion": True, "mlp_tip_m33": False}
#: a variant that predicts a denser curve than the task's M waypoints: trained on the
#: demonstrations' keyframes at that many points (every ``(m − 1) / (M − 1)``-th is one of the
#: task's M keyframes, so its waypoint score reads those); its motion runs through all of them
DENSE_WAYPOINTS = {"mlp_tip_m33": 33}


@dataclass
class Run:
    """One model of a cell: its name, architecture (``""`` for closed forms), initialisation index,
    predictor ``contexts (n, k) -> waypoints (n, M, 3)`` (float64), training statistics (a
    dict, or a callable giving it once the model is trained) and the context start it was
    trained and is tested with."""

    model: str
    arch: str
    init: int
    predict: Callable
    stats: dict | Callable[[], dict] = field(default_factory=dict)
    start: str = "nominal"  # the contexts it sees (:data:`~.data.CONTEXT_STARTS`)

    def statistics(self) -> dict:
        return self.stats() if callable(self.stats) else self.stats


class _Pending:
    """A network's predictor that waits for its training result on first use: ``result()``
    gives ``(hparams, state_dict[, stats])``."""

    def __init__(self, K, T, result: Callable[[], tuple]):
        self._K, self._T, self._result, self._net = K, T, result, None

    def _resolve(self):
        if self._net is None:
            self._out = self._result()
            self._net = _predictor(self._K, self._T, self._out)
        return self._out

    def __call__(self, k):
        self._resolve()
        return self._net(k)

    def stats(self) -> dict:
        out = self._resolve()
        return out[2] if len(out) > 2 else {}


class _Lazy:
    """A predictor made by ``make()`` on first use."""

    def __init__(self, make: Callable[[], Callable]):
        self._make, self._p = make, None

    def __call__(self, k):
        self._p = self._p or self._make()
        return self._p(k)


def _has_gmr() -> bool:
    import importlib.util

    return importlib.util.find_spec("gmr") is not None


def _data_key(K, T) -> str:
    import hashlib

    h = hashlib.sha1()
    for x in (K, T):
        h.update(str(tuple(x.shape)).encode())
        h.update(x.detach().to(torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()


#: trained paper networks of this process, by (recipe, depth, width, seed, epochs, data):
#: ``tdcr experiments all`` trains a network that two experiments share (Table I's and Fig. 3's
#: 2×128 at D = 50) once
_TRAINED: dict[tuple, tuple] = {}


class NetworkJobs:
    """The paper networks of one experiment, requested cell by cell and then trained in groups:
    the networks of one recipe, architecture and D across dataset seeds and initialisations
    train as one stacked model (:func:`~tdcr_torch.training.loop.train_ensemble`), a group per
    worker-process job. A network already trained in this process (:data:`_TRAINED`) is reused."""

    def __init__(self, budget, pool=None):
        self.budget, self.pool = budget, pool
        self.groups: dict[tuple, list] = {}
        self.futures: dict[tuple, object] = {}

    def request(self, K, T, depth: int, width: int, recipe: str, seed: int) -> _Pending:
        epochs = getattr(self.budget, RECIPES[recipe].epochs)
        key = (recipe, depth, width, seed, epochs, _data_key(K, T))
        if key not in _TRAINED:
            gk = (recipe, depth, width, epochs, tuple(K.shape), tuple(T.shape))
            members = self.groups.setdefault(gk, [])
            if key not in [m[0] for m in members]:
                members.append((key, K, T, seed))
        return _Pending(K, T, lambda: self._get(key))

    def submit(self) -> None:
        """Start every group's training (in the process pool; without one, each group trains
        when first needed)."""
        pool = self.pool
        for gk, members in self.groups.items():
            recipe, depth, width, epochs = gk[:4]
            args = ([(K, T, s) for _, K, T, s in members], depth, width, recipe, epochs)
            self.futures[gk] = pool.submit(_train_paper_group, *args) if pool is not None else args

    def _get(self, key) -> tuple:
        if key not in _TRAINED:
            for gk, members in self.groups.items():
                keys = [m[0] for m in members]
                if key in keys:
                    f = self.futures[gk]
                    res = f.result() if hasattr(f, "result") else _train_paper_group(*f)
                    _TRAINED.update(zip(keys, res))
                    break
        return _TRAINED[key]


def _train_paper_group(members, depth, width, recipe: str, epochs: int) -> list[tuple]:
    """Train a group of networks of one architecture and recipe (a worker-process job, one thread:
    two such jobs run side by side on the two cores): ``members`` are ``(K, T, seed)``, each
    network initialised under ``torch.manual_seed(seed)`` and batched in that seed's order.
    Returns ``[(hparams, state_dict)]``."""
    from ...training.loop import train_ensemble

    torch.set_num_threads(1)
    rc = RECIPES[recipe]
    nets = []
    for K, T, seed in members:
        torch.manual_seed(seed)
        net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=depth, width=width, standardize=rc.standardize)
        net.set_scaling(K, T)
        nets.append(net)
    K = torch.stack([m[0] for m in members]).float()
    T = torch.stack([m[1] for m in members]).float()
    res = train_ensemble(nets, K, T, lr=rc.lr, epochs=epochs, batch_size=rc.batch, seeds=[m[2] for m in members])
    hp = {"depth": depth, "width": width, "standardize": rc.standardize}
    return [(hp, r.state) for r in res]


def _predictor(K, T, hp_state) -> Callable:
    hp, state = hp_state[:2]
    net = TrajectoryNetwork(K.shape[1], T.shape[1], **hp)
    net.load_state_dict(state)
    net.eval()
    return lambda k: net(k.float()).detach().double()


def robot_settings(task_name: str, config: str = "mlp_robot") -> dict:
    """The robot terms' weights (``lambda_config``, ``lambda_exec``, ``lambda_motion``,
    ``lambda_body``), ``motion_points``, ``ik`` and ``lr`` of the shipped
    ``configs/<task>/<config>.yaml`` (``mlp_robot`` or ``mlp_motion``: the one place those values live)."""
    import yaml

    from ...utils.resources import shipped_config

    m = yaml.safe_load(shipped_config(f"{task_name}/{config}").read_text())["model"]
    return {**{k: float(m.get(k, 0.0)) for k in ("lambda_config", "lambda_exec", "lambda_motion", "lambda_body")},
            "motion_points": int(m.get("motion_points", 2)), "ik": dict(m.get("ik") or {}),
            "lr": float(m.get("lr", 0.003))}


def variant_settings(task_name: str, variant: str) -> dict:
    """The settings of a ``robot`` or ``motion`` experiment variant: the shipped config's, with
    the weights of the terms the variant leaves out set to 0 (:data:`ROBOT_VARIANTS`,
    :data:`MOTION_VARIANTS`)."""
    if variant in ROBOT_VARIANTS:
        cfg = robot_settings(task_name, "mlp_robot")
        on_c, on_e = ROBOT_VARIANTS[variant]
        cfg.update(lambda_config=cfg["lambda_config"] if on_c else 0.0, lambda_exec=cfg["lambda_exec"] if on_e else 0.0,
                   lambda_motion=0.0, lambda_body=0.0)
    else:
        cfg = robot_settings(task_name, "mlp_motion")
        if not MOTION_VARIANTS[variant]:
            cfg.update(lambda_config=0.0, lambda_exec=0.0, lambda_motion=0.0, lambda_body=0.0)
    return cfg


@functools.lru_cache(maxsize=None)
def _worker_robot(name: str):
    return TendonRobot(name)


@functools.lru_cache(maxsize=None)
def _worker_task(name: str):
    from ...tasks import load_task

    return load_task(name)


def _train_robot_network(task_name: str, robot_name: str, train: Split, val: Split, variant: str, seed: int,
                         epochs: int) -> tuple:
    """One network of the ``robot`` or ``motion`` experiment (a worker-process job, one thread):
    the project recipe (standardized, Adam, full batch) on the objective of
    :class:`~tdcr_torch.training.robot_loss.RobotObjective` with the variant's terms on
    (:func:`variant_settings`), keeping the state with the lowest validation tip MSE (every 20
    epochs and at the end). Returns ``(hparams, state_dict, stats)``."""
    from ...tasks.base import resample_polyline
    from ...training.robot_loss import RobotObjective

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    cfg = variant_settings(task_name, variant)
    lam = {k: cfg[k] for k in ("lambda_config", "lambda_exec", "lambda_motion", "lambda_body")}
    K, T = train.contexts, train.keyframes
    net = TrajectoryNetwork(K.shape[1], T.shape[1], depth=2, width=128, standardize=True)
    net.set_scaling(K, T)
    on = any(v > 0 for v in lam.values())
    robot = _worker_robot(robot_name) if on else None
    paths = envs = None
    k = cfg["motion_points"]
    if lam["lambda_motion"] > 0:
        paths = torch.stack([resample_polyline(t, (T.shape[1] - 1) * (k + 1) + 1) for t in train.tips])
    if lam["lambda_body"] > 0 or lam["lambda_motion"] > 0:  # the body's tissue, the surface the motion lies on
        task = _worker_task(task_name)
        envs = [task.environment(c) for c in K]
    obj = RobotObjective(robot, lam["lambda_config"], lam["lambda_exec"], cfg["ik"], train.q if on else None,
                         lambda_motion=lam["lambda_motion"], lambda_body=lam["lambda_body"], motion_points=k,
                         train_paths=paths, train_envs=envs)
    res = train_network(net, K, T, lr=cfg["lr"], epochs=epochs, seed=seed, objective=obj, q=train.q,
                        validation=(val.contexts, val.keyframes), validate_every=20)
    stats = {"train_s": res.train_s, "best_epoch": res.epoch, "val_tip_mse": res.val_tip_mse,
             **{f"final_{k}": v for k, v in res.terms.items()}}
    return {"depth": 2, "width": 128, "standardize": True}, res.state, stats


def _closed_form(name: str, K, T) -> Callable:
    kind, hp = ZOO[name]
    m = MODELS[kind](K.shape[1], T.shape[1], **hp).double().fit(K, T)
    return lambda x, m=m: m(x).detach().double()


def paper_runs(task, train: Split, D: int, seed: int, budget, jobs, spec) -> list[Run]:
    """The models of a cell of the paper's experiments, trained on the first ``D`` training
    demonstrations: the closed forms of :data:`ZOO`, GMR (where ``gmr`` is installed) and the
    networks ``mlp_<recipe>`` (one per architecture of ``spec.archs(budget)`` and
    initialisation, requested from ``jobs``, a :class:`NetworkJobs`: they predict once trained)."""
    tr = train.rows(0, D)
    K, T = tr.contexts, tr.keyframes
    out = []
    for name in spec.models:
        if name in ZOO:
            out.append(Run(name, "", 0, _closed_form(name, K, T)))
        elif name == "gmr":
            if _has_gmr():  # fitted (with its cross-validation) when the cell is scored
                out.append(Run(name, "", 0, _Lazy(lambda K=K, T=T, s=seed: gmr(K, T, s))))
        else:  # mlp_<recipe>
            for depth, width in spec.archs(budget):
                for i in range(budget.inits):
                    out.append(Run(name, f"{depth}x{width}", i,
                                   jobs.request(K, T, depth, width, name[len("mlp_"):], 1000 * seed + i)))
    return out


def robot_runs(task, train: Split, D: int, seed: int, budget, jobs, spec) -> list[Run]:
    """The variants of the spec (:data:`ROBOT_VARIANTS`, :data:`MOTION_VARIANTS`; a variant of
    :data:`DENSE_WAYPOINTS` on keyframes at its number of points) on the first ``D`` training demonstrations:
    each trains on the first 4/5 and keeps the epoch with the lowest tip MSE on the last 1/5 (a
    job of ``jobs.pool`` started now; the runs predict once it is done)."""
    n_val = max(1, D // 5)
    tr, va = train.rows(0, D - n_val), train.rows(D - n_val, D)
    out = []
    for variant in spec.models:
        trv, vav = (tr, va) if variant not in DENSE_WAYPOINTS else (tr.dense(DENSE_WAYPOINTS[variant]),
                                                                     va.dense(DENSE_WAYPOINTS[variant]))
        args = (task.name, task.robot, trv, vav, variant, 1000 * seed, budget.project_epochs)
        fut = jobs.pool.submit(_train_robot_network, *args) if jobs.pool is not None else None
        p = _Pending(trv.contexts, trv.keyframes,
                     (lambda f=fut: f.result()) if fut is not None else (lambda a=args: _train_robot_network(*a)))
        out.append(Run(variant, "2x128", 0, p, p.stats))
    return out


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


