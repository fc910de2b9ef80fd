"""Training through the robot: the configuration-space and execution losses.

The trajectory network's objective is

    L = tip MSE + λ_q · L_config + λ_exec · L_exec + λ_motion · L_motion + λ_body · L_body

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

* **L_motion** — the whole motion, not only its waypoints: the path through the predicted
  waypoints, with ``motion_points`` points put in every segment (linear in the tip position) and,
  where the demonstrations' environments are given, every point laid onto the tissue (its
  closest surface point, as the planner's path, :mod:`tdcr_torch.planning.motion`; differentiated
  as the projection onto the local tangent plane, ``I − n nᵀ``), goes through the same IK, and
  ``mean ‖FK(IK(path)) − P‖²`` (m²) compares the executed points with the demonstration's
  recorded tip path ``P`` at the same arc-length fractions (its keyframes at
  ``(M − 1)(motion_points + 1) + 1`` points, every ``motion_points + 1``-th one a keyframe);
* **L_body** — the body: ``mean (max_s max(0, depth(p(s))))²`` (m²) over the IK's solutions (at
  the waypoints; with L_motion on, at every point of the path), the largest depth of the
  backbone in the tissue of the demonstration's environment over the checked part of the body
  (:class:`~tdcr_torch.tasks.clearance.BodyMargins`: from 1 cm past the base to 5 mm before the
  tip), through the FK operators and the environment's differentiable depth. A tip-only model
  cannot see it: its gradient moves the waypoints (through ``dq/dT′`` of the IK) where the body
  the IK reaches them with stays out of the tissue.

With every λ = 0 no IK runs and the loss is the tip MSE alone (tested).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor

from ..robot.modes import BackwardMode, Mode
from ..tasks.base import densify

__all__ = ["IKSettings", "RobotObjective", "WarmStart", "body_top", "check_weights", "tip_mse"]


def tip_mse(pred: Tensor, target: Tensor) -> Tensor:
    """The paper's eq. 4: ``mean ‖T′ − T‖²`` over waypoints and coordinates (m²), in ``pred``'s
    dtype and device."""
    return ((pred - target.to(pred)) ** 2).mean()


class WarmStart(Mode):
    """Where the robot terms' IK starts: each waypoint's own last solution (``"cache"``) or the
    demonstration's configuration at that keyframe (``"demo"``)."""

    CACHE = "cache"
    DEMO = "demo"


def check_weights(lambda_config, lambda_exec, lambda_motion=0.0, lambda_body=0.0) -> tuple[float, ...]:
    """The robot terms' weights as floats, in the order given; a one-line ``ValueError`` naming
    the weight unless each is a finite number >= 0 (the one check, for the LightningModule and
    every loop)."""
    out = []
    for name, v in (("lambda_config", lambda_config), ("lambda_exec", lambda_exec), ("lambda_motion", lambda_motion),
                    ("lambda_body", lambda_body)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: must be a number >= 0, got {v!r}")
        out.append(float(v))
    return tuple(out)


def body_top(robot, q: Tensor, envs: list, margins=None) -> Tensor:
    """The body's largest signed depth in the tissue ``(B,)`` (m; negative: clear) of
    configurations ``q (B, n_q)``, row ``b`` against ``envs[b]`` over the checked part of the
    body (:class:`~tdcr_torch.tasks.clearance.BodyMargins`); one FK call for the batch, one depth
    query per distinct environment. Differentiable in ``q``."""
    from ..tasks.clearance import BodyMargins, env_groups

    margins = margins or BodyMargins()
    res = robot.fk(q, check_bounds=False)
    s = res.s
    checked = margins.checked(s)
    depth = torch.full(s.shape, -torch.inf, dtype=res.positions.dtype, device=q.device)
    for rows in env_groups(envs):
        r = torch.tensor(rows, device=q.device)
        depth = depth.index_put((r,), envs[rows[0]].signed_depth(res.positions[r]).to(depth))
    return torch.where(checked, depth, torch.full_like(depth, -torch.inf)).amax(-1)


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
        lambda_config, lambda_exec, lambda_motion, lambda_body: the weights ``λ_q`` (1/m² of tip
            MSE per unit of the dimensionless L_config), ``λ_exec``, ``λ_motion`` and ``λ_body``.
        ik: :class:`IKSettings` or its dict.
        train_q: the training split's keyframe configurations ``(n, M, n_q)`` (the ``"cache"``
            warm start begins there); ``None`` if the warm start comes with every batch only.
        motion_points: the points L_motion puts in every segment between waypoints.
        train_paths: the training demonstrations' recorded tip paths at the motion's points
            ``(n, (M − 1)(motion_points + 1) + 1, 3)`` (m; :meth:`~tdcr_torch.demos.Demonstration.keyframes`
            at that many points); needed by L_motion.
        train_envs: the training demonstrations' environments (``task.environment(κ)``, one per
            row, ``n``); needed by L_body, and L_motion's path lies on them where given.
    """

    def __init__(self, robot, lambda_config: float = 0.0, lambda_exec: float = 0.0, ik: IKSettings | dict | None = None,
                 train_q: Tensor | None = None, *, lambda_motion: float = 0.0, lambda_body: float = 0.0,
                 motion_points: int = 2, train_paths: Tensor | None = None, train_envs: list | None = None):
        self.robot = robot
        self.lambda_config, self.lambda_exec, self.lambda_motion, self.lambda_body = check_weights(
            lambda_config, lambda_exec, lambda_motion, lambda_body)
        self.ik = ik if isinstance(ik, IKSettings) else IKSettings.from_dict(ik)
        if isinstance(motion_points, bool) or not isinstance(motion_points, int) or motion_points < 0:
            raise ValueError(f"motion_points: must be an integer >= 0, got {motion_points!r}")
        self.motion_points = motion_points if self.lambda_motion > 0 else 0
        if self.lambda_motion > 0 and train_paths is None:
            raise ValueError("lambda_motion: needs the training demonstrations' paths (train_paths)")
        if self.lambda_body > 0 and train_envs is None:
            raise ValueError("lambda_body: needs the training demonstrations' environments (train_envs)")
        self._paths = None if train_paths is None else train_paths.detach().to(robot.dtype)
        self._envs = train_envs
        self._cache = None if train_q is None else self._dense_q(train_q.detach().to(robot.dtype)).clone()
        self._cache_tj = None  # tips and Jacobians at the cached solutions (after the first solve)
        self._calls = 0

    @property
    def active(self) -> bool:
        """Whether any robot term is on (otherwise the objective is the tip MSE alone)."""
        return self.lambda_config > 0 or self.lambda_exec > 0 or self.lambda_motion > 0 or self.lambda_body > 0

    def _dense_q(self, q: Tensor) -> Tensor:
        """Configurations ``(..., M, n_q)`` at the motion's points (linear between keyframes,
        ``β`` the shorter way round)."""
        if self.motion_points == 0:
            return q
        return self.robot.wrap_q(densify(q, self.motion_points, self.robot.q_difference))

    def _on_surface(self, path: Tensor, index: Tensor) -> Tensor:
        """``path (B, P, 3)``, row ``b`` on the surface of the environment of training row
        ``index[b]``: the closest points, with the tangent projection ``I − n nᵀ`` as derivative."""
        rows = []
        for b, i in enumerate(index.tolist()):
            x = path[b]
            foot, n = self._envs[i].closest_point(x.detach())
            foot, n = foot.to(x), n.to(x)
            dx = x - x.detach()
            rows.append(foot + dx - n * (n * dx).sum(-1, keepdim=True))
        return torch.stack(rows)

    def __call__(self, pred: Tensor, T: Tensor, Q: Tensor | None = None, index: Tensor | None = None,
                 update_cache: bool = True) -> dict[str, Tensor]:
        """The loss and its terms for predicted waypoints ``pred (B, M, 3)``, demonstrated keyframes
        ``T (B, M, 3)``, their configurations ``Q (B, M, n_q)`` and the batch's positions in the
        training split ``index (B,)`` (L_motion and L_body read the split's paths and
        environments there).

        Returns ``{"loss", "tip_mse"}``, plus ``"config"``, ``"exec"``, ``"unreachable"`` (share of
        waypoints with IK error above ``unreachable_tol``), ``"ik_error"`` (mean, m) and, when on,
        ``"motion"`` and ``"body"`` when the robot terms ran this call; ``loss`` keeps ``pred``'s
        dtype and device."""
        mse = tip_mse(pred, T)
        out = {"tip_mse": mse, "loss": mse}
        run = self.active and self._calls % self.ik.every_n_steps == 0
        self._calls += 1
        if not run:
            return out
        from ..robot.ik import ik_unrolled, implicit_ik

        robot = self.robot
        B, M, _ = pred.shape
        k = self.motion_points + 1  # the waypoints are every k-th point of the path
        path = densify(pred.to(dtype=robot.dtype, device=robot.device), self.motion_points)
        P = path.shape[1]
        Tq = T.to(dtype=robot.dtype, device=robot.device)
        if Q is None and (self.ik.warm_start == WarmStart.DEMO or self._cache is None or index is None):
            raise ValueError("ik.warm_start: needs the keyframe configurations of the batch (Q)")
        if index is None and (self.lambda_motion > 0 or self.lambda_body > 0):
            raise ValueError("index: L_motion and L_body need the batch's rows of the training split")
        if self.lambda_motion > 0 and self._envs is not None:
            path = self._on_surface(path, index.cpu())
        x = path.reshape(B * P, 3)
        cached = self.ik.warm_start == WarmStart.CACHE and self._cache is not None and index is not None
        start = None
        ic = None if index is None else index.cpu()
        if cached:
            q0 = self._cache[ic].to(robot.device)
            if self._cache_tj is not None and bool(self._cache_tj[2][ic].all()):
                start = (self._cache_tj[0][ic].reshape(B * P, 3), self._cache_tj[1][ic].reshape(B * P, 3, -1))
        else:
            q0 = self._dense_q(Q.to(dtype=robot.dtype, device=robot.device))
        q0 = q0.reshape(B * P, -1)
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
            self._cache[ic] = q.detach().reshape(B, P, -1).to(self._cache.device)
            if J is not None:
                if self._cache_tj is None:
                    n = len(self._cache)
                    self._cache_tj = (torch.zeros(n, P, 3, dtype=robot.dtype), torch.zeros(n, P, 3, robot.n_q,
                                                                                           dtype=robot.dtype),
                                      torch.zeros(n, dtype=torch.bool))
                self._cache_tj[0][ic] = tip.detach().reshape(B, P, 3).cpu()
                self._cache_tj[1][ic] = J.reshape(B, P, 3, -1).cpu()
                self._cache_tj[2][ic] = True
        tip_p = tip.reshape(B, P, 3)
        tip_w, q_w = tip_p[:, ::k], q.reshape(B, P, -1)[:, ::k]
        err = torch.linalg.vector_norm(tip_w.detach() - path[:, ::k].detach(), dim=-1)  # the waypoints' IK error
        loss = mse
        if Q is not None:
            dq = robot.q_difference(q_w, Q.to(dtype=robot.dtype, device=robot.device)) / robot.q_span
            l_config = (dq ** 2).mean()
            out["config"] = l_config
            if self.lambda_config > 0:
                loss = loss + self.lambda_config * l_config.to(loss)
        l_exec = ((tip_w - Tq) ** 2).mean()
        out["exec"] = l_exec
        if self.lambda_exec > 0:
            loss = loss + self.lambda_exec * l_exec.to(loss)
        if self.lambda_motion > 0:
            l_motion = ((tip_p - self._paths[ic].to(tip_p)) ** 2).mean()
            out["motion"] = l_motion
            loss = loss + self.lambda_motion * l_motion.to(loss)
        if self.lambda_body > 0:
            envs = [self._envs[int(i)] for i in ic for _ in range(P)]
            pen = body_top(robot, q, envs).clamp_min(0.0)
            l_body = (pen ** 2).mean()
            out["body"] = l_body
            out["body_max"] = pen.detach().max()
            loss = loss + self.lambda_body * l_body.to(loss)
        out["loss"] = loss
        out["unreachable"] = (err > self.ik.unreachable_tol).to(robot.dtype).mean()
        out["ik_error"] = err.mean()
        return out
