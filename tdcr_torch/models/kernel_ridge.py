"""RBF kernel ridge regression ``T' = φ(κ) W``, ``φ(κ) = [exp(−γ ‖κ − x_j‖²)]_j``."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import TrajectoryModel

__all__ = ["RBFKernelRidge"]


class RBFKernelRidge(TrajectoryModel):
    """Kernel ridge regression with an RBF kernel, solved in closed form.

    With the training contexts as centres (default) this is scikit-learn's
    ``KernelRidge(kernel="rbf", gamma=γ, alpha=α)``: ``W = (Φ + α I)⁻¹ T`` with
    ``Φ_ij = exp(−γ ‖x_i − x_j‖²)``. With ``n_centers`` given, that many centres are taken from the
    training contexts (evenly spaced picks, deterministic) and ``W`` solves the primal ridge on
    the features, ``W = (ΦᵀΦ + α I)⁻¹ Φᵀ T`` (``Φ (n, c)``).

    The number of centres fixes the buffer shape; a checkpoint records it (``n_centers`` in
    :meth:`hparams`), so loading rebuilds the module before restoring it.

    Args:
        context_dim, n_waypoints, standardize: see :class:`TrajectoryModel`.
        alpha: ridge penalty (> 0).
        gamma: RBF width (1/m² on raw SI contexts).
        n_centers: ``None`` (all training contexts) or a number of centres.
    """

    closed_form = True
    kind = "kernel_ridge"

    def __init__(self, context_dim: int, n_waypoints: int, alpha: float = 0.01, gamma: float = 10.0,
                 n_centers: int | None = None, standardize: bool = False, n_fitted_centers: int = 0):
        super().__init__(context_dim, n_waypoints, standardize)
        if not alpha > 0 or not gamma > 0:
            raise ValueError(f"alpha and gamma must be > 0, got alpha={alpha}, gamma={gamma}")
        if n_centers is not None and n_centers < 1:
            raise ValueError(f"n_centers: must be >= 1, got {n_centers}")
        self.alpha, self.gamma = float(alpha), float(gamma)
        self.n_centers = None if n_centers is None else int(n_centers)
        c = int(n_fitted_centers)
        self.register_buffer("centers", torch.zeros(c, context_dim, dtype=torch.float64))
        self.register_buffer("W", torch.zeros(c, 3 * n_waypoints, dtype=torch.float64))

    def features(self, z: Tensor) -> Tensor:
        """``φ (B, c)`` of (standardized) contexts ``z (B, k)``."""
        C = self.centers.to(z)
        d2 = (z * z).sum(-1, keepdim=True) - 2 * z @ C.T + (C * C).sum(-1)
        return torch.exp(-self.gamma * d2.clamp_min(0))

    @torch.no_grad()
    def fit(self, contexts: Tensor, trajectories: Tensor) -> "RBFKernelRidge":
        """``contexts (n, k)``, ``trajectories (n, M, 3)``."""
        self.set_scaling(contexts, trajectories)
        X = self._in(self.check_context(contexts).to(self.ctx_mean))
        T = self._t_in(trajectories.to(self.ctx_mean)).reshape(len(X), -1)
        n = len(X)
        if self.n_centers is None or self.n_centers >= n:
            self.centers = X.clone()
            Phi = self.features(X)
            self.W = torch.linalg.solve(Phi + self.alpha * torch.eye(n, dtype=X.dtype, device=X.device), T).contiguous()
        else:
            pick = torch.linspace(0, n - 1, self.n_centers).round().long()
            self.centers = X[pick].clone()
            Phi = self.features(X)
            A = Phi.T @ Phi + self.alpha * torch.eye(self.n_centers, dtype=X.dtype, device=X.device)
            self.W = torch.linalg.solve(A, Phi.T @ T).contiguous()
        # row-major like a loaded buffer: a fitted and a reloaded model run the same matmul
        # (LAPACK returns column-major solutions), so their predictions agree to the bit
        self.fitted.fill_(True)
        return self

    def _forward(self, z: Tensor) -> Tensor:
        if self.centers.shape[0] == 0:
            raise RuntimeError("RBFKernelRidge: not fitted yet")
        return self.features(z) @ self.W.to(z)

    def hparams(self) -> dict:
        return {**super().hparams(), "alpha": self.alpha, "gamma": self.gamma, "n_centers": self.n_centers,
                "n_fitted_centers": int(self.centers.shape[0])}
