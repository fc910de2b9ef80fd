"""Linear ridge regression ``T' = κ W`` (the paper's linear baseline)."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import TrajectoryModel

__all__ = ["LinearRidge"]


class LinearRidge(TrajectoryModel):
    """``W = argmin Σ_i ‖κ_i W − T_i‖² + α ‖W‖²``, solved in closed form:
    ``W = (KᵀK + α I)⁻¹ Kᵀ T`` with ``K (n, k)`` stacked contexts and ``T (n, 3M)`` flattened
    waypoints. No intercept: the paper appends the constant 1 to κ (and it is penalized like every
    other weight, as scikit-learn's ``Ridge(fit_intercept=False)`` does).

    Args:
        context_dim, n_waypoints, standardize: see :class:`TrajectoryModel`.
        alpha: ridge penalty (≥ 0).
    """

    closed_form = True
    kind = "ridge"

    def __init__(self, context_dim: int, n_waypoints: int, alpha: float = 0.1, standardize: bool = False):
        super().__init__(context_dim, n_waypoints, standardize)
        if not alpha >= 0:
            raise ValueError(f"alpha: must be >= 0, got {alpha}")
        self.alpha = float(alpha)
        self.register_buffer("W", torch.zeros(context_dim, 3 * n_waypoints, dtype=torch.float64))

    @torch.no_grad()
    def fit(self, contexts: Tensor, trajectories: Tensor) -> "LinearRidge":
        """``contexts (n, k)``, ``trajectories (n, M, 3)``."""
        self.set_scaling(contexts, trajectories)
        K = self._in(self.check_context(contexts).to(self.W))
        T = self._t_in(trajectories.to(self.W)).reshape(len(K), -1)
        A = K.T @ K + self.alpha * torch.eye(self.context_dim, dtype=K.dtype, device=K.device)
        self.W.copy_(torch.linalg.lstsq(A, K.T @ T).solution if self.alpha == 0 else torch.linalg.solve(A, K.T @ T))
        self.fitted.fill_(True)
        return self

    def _forward(self, z: Tensor) -> Tensor:
        return z @ self.W.to(z)

    def hparams(self) -> dict:
        return {**super().hparams(), "alpha": self.alpha}
