"""One network-training loop outside Lightning, for the experiments' many small networks.

The LightningModule (:class:`~tdcr_torch.training.module.TrajectoryLearner`) is the loop a user
runs (``tdcr fit``). The experiments (:mod:`tdcr_torch.apps.experiments`) fit a few hundred small
networks, for which Lightning's per-step overhead would triple the wall time; they train here, on
the same model class and the same objective
(:class:`~tdcr_torch.training.robot_loss.RobotObjective`: the tip MSE, plus the robot terms when
their weights are set).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .robot_loss import RobotObjective

__all__ = ["TrainResult", "train_network", "train_ensemble"]


@dataclass
class TrainResult:
    """``state``: the returned weights (the best validated state, or the last one without
    validation data); ``epoch``: the epoch they are from; ``val_tip_mse``: their validation tip
    MSE (m², ``inf`` without validation data); ``train_s``: wall time (s); ``terms``: the
    objective's terms at the last validation check (or the last step), as floats."""

    state: dict
    epoch: int
    val_tip_mse: float
    train_s: float
    terms: dict = field(default_factory=dict)


def train_network(net: torch.nn.Module, contexts: Tensor, waypoints: Tensor, *, lr: float, epochs: int,
                  batch_size: int | None = None, seed: int = 0, objective: RobotObjective | None = None,
                  q: Tensor | None = None, validation: tuple[Tensor, Tensor] | None = None,
                  validate_every: int = 20) -> TrainResult:
    """Train ``net`` with Adam on ``contexts (n, k)`` -> ``waypoints (n, M, 3)``.

    Args:
        net: the network (initialised by the caller, e.g. after ``torch.manual_seed``).
        lr, epochs: Adam's learning rate and the number of passes over the data.
        batch_size: samples per step (default: the full batch); batches are drawn in a fresh
            random order each epoch from a generator seeded with ``seed``.
        objective: the loss (default: :class:`RobotObjective` without a robot, the tip MSE).
        q: the training demonstrations' keyframe configurations ``(n, M, n_q)`` for the robot
            terms (passed to the objective with each batch).
        validation: ``(contexts, waypoints)`` of held-out demonstrations: every ``validate_every``
            epochs and after the last, the validation tip MSE is computed and the state with the
            lowest is kept.
    """
    objective = RobotObjective(None) if objective is None else objective
    n = len(contexts)
    batch = n if batch_size is None else int(batch_size)
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
    g = torch.Generator().manual_seed(seed)
    best, best_state, best_epoch = math.inf, None, epochs
    terms: dict = {}
    t0 = time.perf_counter()
    for epoch in range(epochs):
        perm = torch.randperm(n, generator=g) if batch < n else torch.arange(n)
        for i in range(0, n, batch):
            idx = perm[i:i + batch]
            opt.zero_grad(set_to_none=True)
            step = objective(net(contexts[idx]), waypoints[idx], None if q is None else q[idx], idx)
            step["loss"].backward()
            opt.step()
        last = epoch + 1 == epochs
        if validation is not None and ((epoch + 1) % validate_every == 0 or last):
            with torch.no_grad():
                v = float(((net(validation[0]) - validation[1]) ** 2).mean())  # in the wider dtype
            if v < best:
                best, best_epoch = v, epoch + 1
                best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
            terms = {k: float(t.detach()) for k, t in step.items()}
        elif validation is None and last:
            terms = {k: float(t.detach()) for k, t in step.items()}
    state = best_state if best_state is not None else net.state_dict()
    return TrainResult(state=state, epoch=best_epoch, val_tip_mse=best, train_s=time.perf_counter() - t0, terms=terms)


def train_ensemble(nets: list, contexts: Tensor, waypoints: Tensor, *, lr: float, epochs: int,
                   batch_size: int | None = None, seeds: list[int]) -> list[TrainResult]:
    """Train ``E`` networks of one architecture side by side on the tip MSE, each on its own data:
    member ``e`` is :func:`train_network` of ``nets[e]`` on ``contexts[e] (n, k)`` ->
    ``waypoints[e] (n, M, 3)`` with seed ``seeds[e]`` (its own batch order), computed as one
    stacked model (``torch.func.stack_module_state`` and ``vmap`` of the layers; Adam is
    elementwise, so each member's update is its own). Equal to the separate loops up to rounding
    (``tests/test_training.py``); one Python step serves ``E`` networks.

    Args:
        nets: ``E`` :class:`~tdcr_torch.models.mlp.TrajectoryNetwork` of one architecture,
            initialised and scaled (:meth:`set_scaling`) by the caller; trained in place.
        contexts: ``(E, n, k)``; waypoints: ``(E, n, M, 3)`` (m), in the networks' dtype.
        lr, epochs, batch_size: as :func:`train_network`.
        seeds: ``E`` batch-order seeds.
    """
    import copy

    from torch.func import functional_call, stack_module_state, vmap

    E, n = contexts.shape[:2]
    if len(nets) != E or len(seeds) != E or waypoints.shape[:2] != (E, n):
        raise ValueError(f"train_ensemble: {len(nets)} networks, {len(seeds)} seeds, contexts {tuple(contexts.shape)}, "
                         f"waypoints {tuple(waypoints.shape)}: expected E of each")
    M = waypoints.shape[2]
    batch = n if batch_size is None else int(batch_size)
    t0 = time.perf_counter()
    with torch.no_grad():  # each member's standardization, outside the stacked layers
        Z = torch.stack([net._in(k) for net, k in zip(nets, contexts)])
        t_std = torch.stack([net.traj_std.to(waypoints) for net in nets])[:, None, None, :]
        t_mean = torch.stack([net.traj_mean.to(waypoints) for net in nets])[:, None, None, :]
        Z = Z.to(nets[0].net[0].weight.dtype)
    params, _ = stack_module_state([net.net for net in nets])
    params = {k: v.detach().requires_grad_() for k, v in params.items()}
    base = copy.deepcopy(nets[0].net).to("meta")
    layers = vmap(lambda p, z: functional_call(base, p, (z,)))
    opt = torch.optim.Adam(params.values(), lr=lr, fused=True)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    rows = torch.arange(E)[:, None]
    for _ in range(epochs):
        perm = (torch.stack([torch.randperm(n, generator=g) for g in gens]) if batch < n
                else torch.arange(n).expand(E, n))
        for i in range(0, n, batch):
            idx = perm[:, i:i + batch]
            opt.zero_grad(set_to_none=True)
            y = layers(params, Z[rows, idx]).to(waypoints.dtype)
            y = y.reshape(E, -1, M, 3) * t_std + t_mean
            mse = ((y - waypoints[rows, idx]) ** 2).mean(dim=(1, 2, 3))  # each member's tip MSE
            mse.sum().backward()
            opt.step()
    wall = (time.perf_counter() - t0) / E
    out = []
    with torch.no_grad():
        for e, net in enumerate(nets):
            for name, p in net.net.named_parameters():
                p.copy_(params[name][e])
            out.append(TrainResult(state=net.state_dict(), epoch=epochs, val_tip_mse=math.inf, train_s=wall,
                                   terms={"loss": float(mse[e]), "tip_mse": float(mse[e])}))
    return out
