"""Training through the robot: the configuration-space and execution losses.

The trajectory network's objective is

    L = tip MSE + λ_q · L_config + λ_exec · L_exec

* **tip MSE** — the paper's eq. 4, ``mean ‖T′ − T‖²`` over waypoints and coordinates (m²);
* **L_config** — the predicted waypoints ``T′`` go through the differentiable IK
  (:func:`tdcr_torch.robot.ik.ik_unrolled`), and the configurations it reaches are compared with
  the demonstrations' recorded configurations at the keyframes, each variable divided by its range
  (``robot.q_span``: ``τ_max`` for a tension, the insertion range, 2π for ``β``, whose difference
  is taken the shorter way round): ``mean ((q(T′) ⊖ Q) / span)²`` (dimensionless);
* **L_exec** — ``mean ‖FK(IK(T′)) − T‖²`` (m²): where the robot actually ends up for the predicted
  waypoints, against the demonstration. For a reachable waypoint ``FK(IK(T′)) = T′`` and the
  term equals the tip MSE; a waypoint the robot cannot reach is pulled back towards what the
  robot can do (in ``"implicit"`` mode the gradient is the tip error projected onto the directions
  the free variables can move: zero along a direction that only a slack tendon or a tendon at
  ``τ_max`` could serve).

Settings (``ik`` in the YAML, plain types so checkpoints load with ``weights_only=True``):

* ``mode``: the IK's backward mode, ``"implicit"`` (default: the implicit function theorem at the
  solution, first derivatives; affordable), ``"unroll"`` or ``"truncated"`` (``steps`` recorded
  Gauss–Newton steps, second derivatives through the strain solve; seconds per batch: tests and
  small cases);
* ``warm_start``: ``"cache"`` (default: each waypoint from its own last solution, the first time
  from the demonstration's configuration; the predictions move little between steps, so the
  solve is one or two LM iterations) or ``"demo"`` (always from the demonstration's
  configuration at that keyframe);
* ``tol`` (m), ``max_iter``: the solve's tolerance and iteration limit (no random restarts: a
  local solve from the warm start, so the configuration stays on the demonstration's branch);
* ``steps``: recorded steps of ``"unroll"``/``"truncated"``;
* ``every_n_steps``: add the robot terms every N optimizer steps (1: every step);
* ``unreachable_tol`` (m): a waypoint whose IK error exceeds it counts as unreachable (logged
  share ``unreachable``).

With ``λ_q = λ_exec = 0`` no IK runs and the loss is the tip MSE alone (tested).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor

from ..robot.modes import BackwardMode, Mode

__all__ = ["IKSettings", "RobotObjective", "WarmStart", "check_weights", "tip_mse"]


def tip_mse(pred: Tensor, target: Tensor) -> Tensor:
    """The paper's eq. 4: ``mean ‖T′ − T‖²`` over waypoints and coordinates (m²), in ``pred``'s
    dtype and device."""
    return ((pred - target.to(pred)) ** 2).mean()


class WarmStart(Mode):
    """Where the robot terms' IK starts: each waypoint's own last solution (``"cache"``) or the
    demonstration's configuration at that keyframe (``"demo"``)."""

    CACHE = "cache"
    DEMO = "demo"


def check_weights(lambda_config, lambda_exec) -> tuple[float, float]:
    """The robot terms' weights as floats; a one-line ``ValueError`` naming the weight unless
    each is a finite number >= 0 (the one check, for the LightningModule and every loop)."""
    for name, v in (("lambda_config", lambda_config), ("lambda_exec", lambda_exec)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: must be a number >= 0, got {v!r}")
    return float(lambda_config), float(lambda_exec)


@dataclass(frozen=True)
class IKSettings:
    mode: str = "implicit"
    warm_start: str = "cache"
    tol: float = 1e-5
    max_iter: int = 20
    steps: int = 5
    every_n_steps: int = 1
    unreachable_tol: float = 1e-3

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "ik") -> "IKSettings":
        """From plain types; one-line ``ValueError`` naming the field for anything wrong."""
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"{where}.{extra[0]}: unknown setting (expected one of {', '.join(sorted(names))})")
        out = cls(**d)
        BackwardMode.resolve(out.mode, f"{where}.mode")
        WarmStart.resolve(out.warm_start, f"{where}.warm_start")
        for k in ("tol", "unreachable_tol"):
            v = getattr(out, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{where}.{k}: must be a number > 0 (m), got {v!r}")
        for k in ("max_iter", "steps", "every_n_steps"):
            v = getattr(out, k)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{where}.{k}: must be an integer >= 1, got {v!r}")
        return out

    def to_dict(self) -> dict:
        return asdict(self)


class RobotObjective:
    """The objective above for one robot and one training split.

    Args:
        robot: the :class:`~tdcr_torch.robot.TendonRobot` (float64 recommended; predictions are
            cast to its dtype and device, gradients flow back through the cast).
        lambda_config, lambda_exec: the weights ``λ_q`` (1/m² of tip MSE per unit of the
            dimensionless L_config) and ``λ_exec``.
        ik: :class:`IKSettings` or its dict.
        train_q: the training split's keyframe configurations ``(n, M, n_q)`` (the ``"cache"``
            warm start begins there); ``None`` if the warm start comes with every batch only.
    """

    def __init__(self, robot, lambda_config: float = 0.0, lambda_exec: float = 0.0, ik: IKSettings | dict | None = None,
                 train_q: Tensor | None = None):
        self.robot = robot
        self.lambda_config, self.lambda_exec = check_weights(lambda_config, lambda_exec)
        self.ik = ik if isinstance(ik, IKSettings) else IKSettings.from_dict(ik)
        self._cache = None if train_q is None else train_q.detach().to(robot.dtype).clone()
        self._cache_tj = None  # tips and Jacobians at the cached solutions (after the first solve)
        self._calls = 0

    @property
    def active(self) -> bool:
        """Whether any robot term is on (otherwise the objective is the tip MSE alone)."""
        return self.lambda_config > 0 or self.lambda_exec > 0

    def __call__(self, pred: Tensor, T: Tensor, Q: Tensor | None = None, index: Tensor | None = None,
                 update_cache: bool = True) -> dict[str, Tensor]:
        """The loss and its terms for predicted waypoints ``pred (B, M, 3)``, demonstrated keyframes
        ``T (B, M, 3)``, their configurations ``Q (B, M, n_q)`` and the batch's positions in the
        training split ``index (B,)``.

        Returns ``{"loss", "tip_mse"}``, plus ``"config"``, ``"exec"``, ``"unreachable"`` (share of
        waypoints with IK error above ``unreachable_tol``) and ``"ik_error"`` (mean, m) when the
        robot terms ran this call; ``loss`` keeps ``pred``'s dtype and device."""
        mse = tip_mse(pred, T)
        out = {"tip_mse": mse, "loss": mse}
        run = self.active and self._calls % self.ik.every_n_steps == 0
        self._calls += 1
        if not run:
            return out
        from ..robot.ik import ik_unrolled, implicit_ik

        robot = self.robot
        B, M, _ = pred.shape
        x = pred.to(dtype=robot.dtype, device=robot.device).reshape(B * M, 3)
        Tq = T.to(dtype=robot.dtype, device=robot.device)
        if Q is None and (self.ik.warm_start == WarmStart.DEMO or self._cache is None or index is None):
            raise ValueError("ik.warm_start: needs the keyframe configurations of the batch (Q)")
        cached = self.ik.warm_start == WarmStart.CACHE and self._cache is not None and index is not None
        start = None
        if cached:
            ic = index.cpu()
            q0 = self._cache[ic].to(robot.device)
            if self._cache_tj is not None and bool(self._cache_tj[2][ic].all()):
                start = (self._cache_tj[0][ic].reshape(B * M, 3), self._cache_tj[1][ic].reshape(B * M, 3, -1))
        else:
            q0 = Q.to(dtype=robot.dtype, device=robot.device)
        q0 = q0.reshape(B * M, -1)
        solve = {"tol": self.ik.tol, "max_iter": self.ik.max_iter, "restarts": 0}
        if start is not None:
            solve["q0_tip_jacobian"] = start
        if self.ik.mode == BackwardMode.IMPLICIT:
            q, tip, J = implicit_ik(robot, x, q0, **solve)
        else:
            solve.pop("q0_tip_jacobian", None)
            (q, tip), J = ik_unrolled(robot, x, q0, backward_mode=self.ik.mode, steps=self.ik.steps, with_tip=True,
                                      solve_kwargs=solve), None
        if update_cache and cached:
            self._cache[ic] = q.detach().reshape(B, M, -1).to(self._cache.device)
            if J is not None:
                if self._cache_tj is None:
                    n = len(self._cache)
                    self._cache_tj = (torch.zeros(n, M, 3, dtype=robot.dtype), torch.zeros(n, M, 3, robot.n_q,
                                                                                           dtype=robot.dtype),
                                      torch.zeros(n, dtype=torch.bool))
                self._cache_tj[0][ic] = tip.detach().reshape(B, M, 3).cpu()
                self._cache_tj[1][ic] = J.reshape(B, M, 3, -1).cpu()
                self._cache_tj[2][ic] = True
        err = torch.linalg.vector_norm(tip.detach() - x.detach(), dim=-1)
        loss = mse
        if Q is not None:
            dq = robot.q_difference(q, Q.to(dtype=robot.dtype, device=robot.device).reshape(B * M, -1)) / robot.q_span
            l_config = (dq ** 2).mean()
            out["config"] = l_config
            if self.lambda_config > 0:
                loss = loss + self.lambda_config * l_config.to(loss)
        l_exec = ((tip.reshape(B, M, 3) - Tq) ** 2).mean()
        out["exec"] = l_exec
        if self.lambda_exec > 0:
            loss = loss + self.lambda_exec * l_exec.to(loss)
        out["loss"] = loss
        out["unreachable"] = (err > self.ik.unreachable_tol).to(robot.dtype).mean()
        out["ik_error"] = err.mean()
        return out
