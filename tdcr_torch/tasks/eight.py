"""Figure-eight on a plane (paper_plane robot, tensions only).

Context ``κ = [p_ref (3), w, h, 1]``: ``p_ref`` is drawn from a ``0.08 m × 0.04 m`` rectangle
(width × height) on the task plane, ``w, h ~ U(0.01, 0.04) m``. The ideal curve is the closed,
self-intersecting Lissajous figure-eight (an upright "8")

    a(u) = (w/2) sin(4πu),   b(u) = (h/2) sin(2πu),   u ∈ [0, 1],

in the plane's (width, height) coordinates about ``p_ref``: it starts and ends at ``p_ref`` (the
crossing point), spans exactly ``w × h``, and traces the upper loop first.

Reference frame (the paper's normalization): ``p' = p_ref + (p − p_ref) / (40 w, 1, 40 h)`` along
the plane's (width, normal, height) axes maps every demonstration to the scale of a
``0.025 m × 0.025 m`` eight.

The default plane (``configs/tasks/eight.yaml``) is tilted 0.9 rad from vertical to follow the
paper_plane robot's reachable shell; every point of the ``0.12 m × 0.08 m`` region a context can
use was checked reachable by IK (``tests/test_tasks.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from . import config
from .base import Protocol, Task, point_and_pair_fields, sample_point_and_pair
from .geometry import Plane

__all__ = ["EightTask"]

_ANG = 0.9
DEFAULT_PLANE = dict(origin=[0.094, 0.0, 0.125], width=[0.0, -1.0, 0.0],
                     height=[-math.cos(_ANG), 0.0, math.sin(_ANG)])


@dataclass
class EightTask(Task):
    robot: str = "paper_plane"
    protocol: Protocol = Protocol(50, 50, 9)
    plane: Plane = None
    p_ref_size: tuple[float, float] = (0.08, 0.04)  # width, height of the start rectangle (m)
    size_range: tuple[float, float] = (0.01, 0.04)  # w, h ~ U(lo, hi) (m)

    name = "eight"
    closed = True
    CONFIG_FIELDS = {"plane": config.plane, "p_ref_size": config.sizes, "size_range": config.value_range}

    def metric(self, train_contexts=None, train_keyframes=None):
        """The authors' eight score (:class:`~tdcr_torch.evaluation.metrics.ReferenceDisplacement`):
        the Fréchet distance of the executed tips' displacement from their start to the training
        demonstrations' mean displacement, in the reference frame (:meth:`to_reference`), with
        the demonstrations' own scores as the human band."""
        from ..evaluation.metrics import ReferenceDisplacement

        return ReferenceDisplacement(self, train_contexts, train_keyframes)

    def __post_init__(self):
        if self.plane is None:
            self.plane = Plane(**DEFAULT_PLANE)

    @property
    def fields(self):
        return point_and_pair_fields(("w", "h"), self.size_range)

    def sample_contexts(self, n, generator):
        return sample_point_and_pair(self.plane, self.p_ref_size, self.size_range, n, generator)

    def environment(self, kappa):
        return self.plane

    def ideal_curve(self, kappa, n_points=400):
        k = self.check_context(kappa)
        u = torch.linspace(0, 1, n_points, dtype=torch.float64)
        w, h = k[3], k[4]
        a = 0.5 * w * torch.sin(4 * math.pi * u)
        b = 0.5 * h * torch.sin(2 * math.pi * u)
        c0 = self.plane.to_plane(k[:3])
        c = torch.stack((c0[0] + a, torch.zeros_like(a), c0[2] + b), -1)
        out = self.plane.from_plane(c)
        out[-1] = out[0]  # closed exactly
        return out

    def workspace_center(self):
        return self.plane.origin.clone()

    def tangent_frame(self, kappa):
        k = self.check_context(kappa)
        P = self.plane
        return k[:3], P.width.clone(), P.height.clone(), P.normal

    def to_reference(self, kappa, p):
        k = self.check_context(kappa)
        w, h = k[..., 3], k[..., 4]
        pr = k[..., :3]
        scale = torch.stack((40 * w, torch.ones_like(w), 40 * h), -1)[..., None, :]
        P = self.plane
        d = p - pr[..., None, :]
        axes = torch.stack((P.width, P.normal, P.height)).to(p)  # (3, 3) rows
        local = d @ axes.T / scale
        return pr[..., None, :] + local @ axes
