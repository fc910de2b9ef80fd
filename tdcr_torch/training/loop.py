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

__all__ = ["TrainResult", "train_network"]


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
