"""The model interface: context ``κ (B, k)`` -> trajectory ``(B, M, 3)`` (m).

All three models (:class:`~.ridge.LinearRidge`, :class:`~.kernel_ridge.RBFKernelRidge`,
:class:`~.mlp.TrajectoryNetwork`) are ``nn.Module``s with the same constructor core
``(context_dim, n_waypoints, standardize=False)`` and the same ``forward``. Closed-form models
additionally implement ``fit(contexts, trajectories)``; their solution lives in buffers, so a
``state_dict`` restores them exactly.

Optional standardization (``standardize=True``): contexts are z-scored per entry (the constant
bias entry, with zero spread, is left as is) and trajectories per coordinate before the model
sees them, and predictions are mapped back. The default (``False``) reproduces the paper: raw SI
contexts with the constant 1 appended, raw waypoints in metres.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["TrajectoryModel"]


class TrajectoryModel(nn.Module):
    """Base class. Subclasses implement ``_forward(z) -> (B, M*3)`` on (standardized) contexts."""

    closed_form = False
    kind = "model"  # the registry name (models.MODELS), saved in checkpoints

    def __init__(self, context_dim: int, n_waypoints: int, standardize: bool = False):
        super().__init__()
        if context_dim < 1 or n_waypoints < 1:
            raise ValueError(f"context_dim and n_waypoints must be >= 1, got {context_dim}, {n_waypoints}")
        self.context_dim = int(context_dim)
        self.n_waypoints = int(n_waypoints)
        self.standardize = bool(standardize)
        self.register_buffer("ctx_mean", torch.zeros(context_dim, dtype=torch.float64))
        self.register_buffer("ctx_std", torch.ones(context_dim, dtype=torch.float64))
        self.register_buffer("traj_mean", torch.zeros(3, dtype=torch.float64))
        self.register_buffer("traj_std", torch.ones(3, dtype=torch.float64))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # ------------------------------------------------------------------ scaling
    def set_scaling(self, contexts: Tensor, trajectories: Tensor) -> None:
        """Fit the standardization to training data (no-op unless ``standardize``)."""
        if not self.standardize:
            return
        c = contexts.to(self.ctx_mean)
        t = trajectories.to(self.traj_mean).reshape(-1, 3)
        std = c.std(0, unbiased=False)
        const = std < 1e-12
        self.ctx_mean.copy_(torch.where(const, torch.zeros_like(std), c.mean(0)))
        self.ctx_std.copy_(torch.where(const, torch.ones_like(std), std))
        self.traj_mean.copy_(t.mean(0))
        self.traj_std.copy_(t.std(0, unbiased=False).clamp_min(1e-12))

    def _in(self, kappa: Tensor) -> Tensor:
        return (kappa - self.ctx_mean.to(kappa)) / self.ctx_std.to(kappa)

    def _t_in(self, traj: Tensor) -> Tensor:
        return (traj - self.traj_mean.to(traj)) / self.traj_std.to(traj)

    def _out(self, y: Tensor) -> Tensor:
        y = y.reshape(*y.shape[:-1], self.n_waypoints, 3)
        return y * self.traj_std.to(y) + self.traj_mean.to(y)

    def check_context(self, kappa: Tensor) -> Tensor:
        if not isinstance(kappa, Tensor):
            kappa = torch.as_tensor(kappa, dtype=torch.float64)
        if kappa.ndim != 2 or kappa.shape[-1] != self.context_dim:
            raise ValueError(f"context: expected shape (B, {self.context_dim}), got {tuple(kappa.shape)}")
        if not bool(torch.isfinite(kappa).all()):
            raise ValueError("context: contains NaN or inf")
        return kappa

    # ------------------------------------------------------------------ API
    def forward(self, kappa: Tensor) -> Tensor:
        """Trajectories ``(B, M, 3)`` (m) for contexts ``(B, k)``."""
        kappa = self.check_context(kappa)
        return self._out(self._forward(self._in(kappa)))

    def _forward(self, z: Tensor) -> Tensor:
        raise NotImplementedError

    def hparams(self) -> dict:
        """Constructor arguments as plain types (saved in checkpoints)."""
        return {"context_dim": self.context_dim, "n_waypoints": self.n_waypoints, "standardize": self.standardize}
