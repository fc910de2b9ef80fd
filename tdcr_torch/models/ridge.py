"""Linear ridge regression ``T' = κ W`` (the paper's linear baseline)."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import TrajectoryModel

__all__ = ["LinearRidge", "PINV_RTOL"]

#: singular values of the context matrix below this fraction of the largest are dropped by the
#: unpenalized fit (α = 0): directions the contexts do not span get no weight
PINV_RTOL = 1e-10


class LinearRidge(TrajectoryModel):
    """``W = argmin Σ_i ‖κ_i W − T_i‖² + α ‖W‖²``, solved in closed form:
    ``W = (KᵀK + α I)⁻¹ Kᵀ T`` with ``K (n, k)`` stacked contexts and ``T (n, 3M)`` flattened
    waypoints. No separate intercept: κ ends in the constant 1, whose weight is penalized like
    every other (scikit-learn's ``Ridge(fit_intercept=False)``; the authors' scripts use
    ``fit_intercept=True``, an unpenalized intercept: see ``reports/README.md``). With ``α = 0``
    the fit is the minimum-norm least-squares solution ``W = K⁺ T`` (SVD, singular values below
    :data:`PINV_RTOL` of the largest dropped), which is unique when context columns are linearly
    dependent, as ``[p_ref, 1]`` are when ``p_ref`` lies on a plane.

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
        if self.alpha == 0:  # minimum-norm least squares: context columns may be dependent (p_ref on a plane)
            self.W.copy_(torch.linalg.pinv(K, rtol=PINV_RTOL) @ T)
        else:
            A = K.T @ K + self.alpha * torch.eye(self.context_dim, dtype=K.dtype, device=K.device)
            self.W.copy_(torch.linalg.solve(A, K.T @ T))
        self.fitted.fill_(True)
        return self

    def _forward(self, z: Tensor) -> Tensor:
        return z @ self.W.to(z)

    def hparams(self) -> dict:
        return {**super().hparams(), "alpha": self.alpha}
