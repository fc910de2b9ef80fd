"""The trajectory network: a ReLU MLP from context to waypoints (the paper's best: 2 × 128)."""

from __future__ import annotations

from torch import Tensor, nn

from .base import TrajectoryModel

__all__ = ["TrajectoryNetwork"]


class TrajectoryNetwork(TrajectoryModel):
    """``depth`` hidden layers of ``width`` ReLU units, linear output ``3M``; trained with the MSE
    of the paper's eq. 4, ``(1/n) Σ_i ‖f(κ_i) − T_i‖²`` (mean over waypoints and coordinates).

    Args:
        context_dim, n_waypoints, standardize: see :class:`TrajectoryModel`.
        depth, width: hidden layers and units.
    """

    kind = "mlp"

    def __init__(self, context_dim: int, n_waypoints: int, depth: int = 2, width: int = 128, standardize: bool = False):
        super().__init__(context_dim, n_waypoints, standardize)
        if depth < 1 or width < 1:
            raise ValueError(f"depth and width must be >= 1, got {depth}, {width}")
        self.depth, self.width = int(depth), int(width)
        layers, d = [], context_dim
        for _ in range(depth):
            layers += [nn.Linear(d, width), nn.ReLU()]
            d = width
        layers.append(nn.Linear(d, 3 * n_waypoints))
        self.net = nn.Sequential(*layers)

    def _forward(self, z: Tensor) -> Tensor:
        return self.net(z.to(self.net[0].weight.dtype)).to(z.dtype)

    def hparams(self) -> dict:
        return {**super().hparams(), "depth": self.depth, "width": self.width}
