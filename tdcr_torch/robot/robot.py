"""The tendon robot as a torch module: batched, differentiable forward kinematics.

Fast path (``TendonRobot.fk``): the body-frame strains solve a local equilibrium at every arc
length (:mod:`tdcr_torch.robot.statics`), all points at once (at every integration point, or at
``n_colloc`` Chebyshev points and interpolated, :mod:`tdcr_torch.robot.collocation`); the pose
then follows from
``p' = R v, R' = R û`` by exact SE(3) exponentials of a fourth-order Magnus expansion on the
node grid (:func:`tdcr_torch.robot.lie.magnus4_simpson`). Constant strains (a straight tendon) are
integrated exactly. A multi-segment robot (tendons that end before the tip,
:attr:`~tdcr_torch.robot.spec.RobotSpec.segments`) runs these stages segment by segment, with a
node on every termination (:meth:`TendonRobot.node_counts`). The full Rucker ODE reference path, which also takes tip loads, is
:func:`tdcr_torch.robot.cosserat_ode.fk_ode`.

Backends (``TendonRobot(backend=...)``): every stage of that path (routing, strain solve, pose
chain, length integrands) is a method of a :class:`~tdcr_torch.robot.backends.Backend`, chosen by
name from :data:`~tdcr_torch.robot.backends.BACKENDS` (``"c"``, the CPU default: the C kernels as
differentiable torch operators; ``"inductor"``; ``"eager"``, the reference). A backend with a
one-call forward (``Backend.fused``: ``"c"``) runs the whole FK as one native call
(:meth:`~tdcr_torch.robot.backends.Backend.fk_forward`, from :meth:`TendonRobot._fused_plan`)
when it records no graph, and when it records an implicit-gradient graph (its backward one
native call too); otherwise (``grad_mode="unroll"``, the other backends), and as the
reference, the stages.

Frames and units: base frame at the origin with the backbone along +z (rotated about z by ``β``
when rotation is enabled); metres, newtons, radians.
"""

from __future__ import annotations

import math
import sys

from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

import numpy as np

from ..utils.threads import threads_for
from .collocation import clenshaw_curtis_weights, interp_matrix, lobatto_points
from .backends import BACKENDS, Backend, resolve_backend
from .lie import rot_z, wrap_angle
from .modes import GradMode
from .routing import poly_coeffs, routing, routing_soa
from .spec import RobotSpec, load_robot

__all__ = ["FKResult", "TendonRobot", "BACKENDS"]

_HOST_CHECK = 256  # configurations up to this many numbers are read whole by TendonRobot._in_box, larger by column


@dataclass(frozen=True)
class _SegmentGrid:
    """One segment's strain-solve points. ``B|1`` is 1 when they are shared by the batch.

    Attributes:
        h: node spacing ``(B|1,)`` (m).
        s, sigma: exposed and material arc length of the solve points ``(B|1, P)`` (m).
        M: ``(2S_k − 1, P)`` interpolation to the half-step grid, or ``None`` (the points are the
            grid).
        w: Clenshaw–Curtis weights ``(P,)`` on ``[0, 1]``, or ``None``.
        n_nodes: the segment's nodes ``S_k``, both ends included.
        s_nodes, sigma_nodes: arc lengths of its nodes ``(B|1, S_k)`` (m).
        loaded: ``(B|1, N)`` 1 for the tendons that run through the segment, 0 for those ended
            before it; ``None`` when all do.
    """

    h: Tensor
    s: Tensor
    sigma: Tensor
    M: Tensor | None
    w: Tensor | None
    n_nodes: int
    s_nodes: Tensor
    sigma_nodes: Tensor
    loaded: Tensor | None


@dataclass
class FKResult:
    """Forward-kinematics output. ``...`` is the batch shape of ``q``; ``S`` nodes; ``N`` tendons.

    Attributes:
        tip: tip position ``(..., 3)`` (m).
        positions: backbone node positions ``(..., S, 3)`` (m), ``positions[..., 0, :] = 0``.
        rotations: node frames ``(..., S, 3, 3)`` (columns: body axes in the base frame).
        s: exposed arc length of the nodes, ``(..., S)`` (m), from 0 at the base to ``ℓ``.
        sigma: material coordinate of the nodes ``σ = L − ℓ + s``, ``(..., S)`` (m).
        v, u: body-frame linear and angular strains at the nodes, ``(..., S, 3)`` (1, 1/m); at
            a tendon termination (a multi-segment robot) the proximal limit, the ending tendons
            still loading it, as at the tip.
        tendon_lengths: length of each tendon's path over the exposed backbone, up to its end
            ``(..., N)`` (m).
        backbone_length: deformed exposed backbone length ``∫|v| ds`` ``(...)`` (m).
        residual: last Newton correction of the strain solve, max-norm relative to
            ``max(1, |x|_∞)`` ``(...)``.
        converged: ``residual`` below the tolerance ``(...)``.
        iterations: Newton iterations used (largest over the batch).
    """

    tip: Tensor
    positions: Tensor
    rotations: Tensor
    s: Tensor
    sigma: Tensor
    v: Tensor
    u: Tensor
    tendon_lengths: Tensor
    backbone_length: Tensor
    residual: Tensor
    converged: Tensor
    iterations: int

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def index(self, idx) -> "FKResult":
        """The results of the batch elements ``idx`` (an index or mask into the leading batch
        dimension); ``iterations`` is kept."""
        return FKResult(**{f.name: (getattr(self, f.name) if f.name == "iterations" else getattr(self, f.name)[idx])
                           for f in fields(self)})


def _join(parts: list[Tensor]) -> Tensor:
    """``torch.cat(parts, 1)`` by copies into one allocation (for ``(B, S_k, 3, 3)`` pieces
    torch.cat's strided kernel is several times slower than the copies)."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    out = first.new_empty(first.shape[0], sum(p.shape[1] for p in parts), *first.shape[2:])
    o = 0
    for p in parts:
        out[:, o:o + p.shape[1]] = p
        o += p.shape[1]
    return out


class TendonRobot(nn.Module):
    """A tendon-driven continuum robot built from a :class:`RobotSpec`.

    Args:
        spec: the robot (or a path / shipped name understood by :func:`load_robot`).
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        device: where the constants live; ``q`` passed to :meth:`fk` must be on the same device.

    The configuration is ``q = [τ_1..τ_N, ℓ, β]`` (``ℓ`` only with insertion, ``β`` only with
    rotation); ``n_q`` is its length, ``q_lower``/``q_upper`` the box bounds (for ``β`` these are
    ``[−π, π)``, a wrap rather than a bound).
    """

    def __init__(
        self, spec: RobotSpec | str, dtype: torch.dtype = torch.float64, device=None, n_colloc: int | None = None,
        backend: str = "auto",
    ):
        """``n_colloc`` overrides the spec's ``backbone.n_colloc`` (strain-solve points).

        ``backend`` chooses how FK runs (:mod:`tdcr_torch.robot.backends`; results agree to
        rounding, tests check every output field and the gradients):

        * ``"auto"`` (default): ``"c"`` where the C kernels build (the CPU with a system C
          compiler; built on first use, then cached on disk), ``"eager"`` otherwise.
        * ``"c"``: the C kernels as torch operators, forward and backward (first derivatives;
          ``grad_mode="unroll"`` runs eager). CPU only.
        * ``"inductor"``: TorchInductor kernels for the stages that record no graph, eager with a
          graph (the first calls per dtype compile).
        * ``"eager"``: torch operations only (the reference path).

        An unknown name, or a backend that cannot run here, is a one-line ``ValueError``
        starting ``backend:``."""
        super().__init__()
        if not isinstance(spec, RobotSpec):
            spec = load_robot(spec)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self._backend = resolve_backend(backend, dtype, device, spec.n_tendons)
        self.backend_request = backend
        self.spec = spec
        bb = spec.backbone
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("theta_c", poly_coeffs([t.theta for t in spec.tendons], **kw), persistent=False)
        self.register_buffer("dist_c", poly_coeffs([t.distance for t in spec.tendons], **kw), persistent=False)
        self.register_buffer("kse", torch.tensor(bb.stiffness_se, **kw), persistent=False)
        self.register_buffer("kbt", torch.tensor(bb.stiffness_bt, **kw), persistent=False)
        self.register_buffer("_ends", torch.tensor(spec.tendon_ends, **kw), persistent=False)
        lo = [0.0] * spec.n_tendons
        hi = [t.max_tension for t in spec.tendons]
        if spec.insertion:
            lo.append(spec.insertion_range[0])
            hi.append(spec.insertion_range[1])
        if spec.rotation:
            lo.append(-torch.pi)
            hi.append(torch.pi)
        self.register_buffer("q_lower", torch.tensor(lo, **kw), persistent=False)
        self.register_buffer("q_upper", torch.tensor(hi, **kw), persistent=False)
        self._grid_cache: dict = {}
        self._plans: dict = {}  # (S, n_colloc) -> _fused_plan, for the current dtype and device
        self._box: dict = {}  # check_bounds -> the configuration box, for _in_box
        self.n_colloc = spec.backbone.n_colloc if n_colloc is None else int(n_colloc)

    # ------------------------------------------------------------------ properties
    @property
    def dtype(self) -> torch.dtype:
        return self.kse.dtype

    @property
    def device(self) -> torch.device:
        return self.kse.device

    @property
    def n_q(self) -> int:
        return self.spec.n_q

    @property
    def n_tendons(self) -> int:
        return self.spec.n_tendons

    @property
    def length(self) -> float:
        return self.spec.backbone.length

    def home(self, batch_shape: tuple[int, ...] = ()) -> Tensor:
        """The rest configuration: zero tension, fully inserted, no rotation. ``(*batch_shape, n_q)``."""
        q = torch.zeros(*batch_shape, self.n_q, dtype=self.dtype, device=self.device)
        if self.spec.insertion:
            q[..., self.n_tendons] = self.spec.insertion_range[1]
        return q

    @property
    def q_span(self) -> Tensor:
        """The range of each configuration variable ``(n_q,)``: ``τ_max`` for the tensions, the
        insertion range, ``2π`` for ``β``. The one scale for configuration-space metrics (the
        implicit IK's minimum-norm metric, the configuration loss)."""
        span = self.q_upper - self.q_lower
        if self.spec.rotation:
            span = torch.cat((span[:-1], torch.full((1,), 2 * math.pi, dtype=span.dtype, device=span.device)))
        return span

    def q_difference(self, a: Tensor, b: Tensor) -> Tensor:
        """``a − b`` for configurations ``(..., n_q)``, with the rotation ``β`` (when enabled)
        taken the shorter way round, in ``[−π, π)``: the one configuration difference every
        distance, step limit and interpolation uses (a 1 mm change of a target can move ``β``
        from 3.14 to −3.13, a raw difference of 6.27 rad for a 0.01 rad turn)."""
        d = a - b
        if self.spec.rotation:
            d = torch.cat((d[..., :-1], wrap_angle(d[..., -1:])), -1)
        return d

    def wrap_q(self, q: Tensor) -> Tensor:
        """``q`` with ``β`` (when enabled) wrapped into ``[−π, π)``."""
        if not self.spec.rotation:
            return q
        return torch.cat((q[..., :-1], wrap_angle(q[..., -1:])), -1)

    def split_q(self, q: Tensor) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """``q (..., n_q)`` -> tensions ``(..., N)``, insertion ``(...)`` or None, rotation or None."""
        N = self.n_tendons
        tau = q[..., :N]
        ell = q[..., N] if self.spec.insertion else None
        beta = q[..., -1] if self.spec.rotation else None
        return tau, ell, beta

    def check_q(self, q: Tensor, name: str = "q", check_bounds: bool = True) -> Tensor:
        """Validate a configuration tensor; raises ``ValueError`` naming ``name``.

        With ``check_bounds`` (default) tensions must lie in ``[0, τ_max]`` (a tendon cannot push;
        beyond ``τ_max`` the model is outside the robot's rating); ``check_bounds=False`` lets
        research code evaluate the mechanics anyway. Insertion is always range-checked."""
        if not isinstance(q, Tensor):
            q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        if q.ndim == 0 or q.shape[-1] != self.n_q:
            raise ValueError(
                f"{name}: expected shape (..., {self.n_q}) ordered {self.spec.q_names}, got {tuple(q.shape)}"
            )
        if q.dtype != self.dtype:
            raise ValueError(f"{name}: dtype {q.dtype} does not match the robot's {self.dtype}")
        if self._in_box(q, check_bounds):
            return q
        if not bool(torch.isfinite(q).all()):
            raise ValueError(f"{name}: contains NaN or inf")
        if check_bounds:
            tau = q[..., : self.n_tendons]
            hi_t = self.q_upper[: self.n_tendons].to(tau)
            bad = ((tau < -1e-9 * hi_t) | (tau > hi_t * (1 + 1e-9))).reshape(-1, self.n_tendons).any(0)
            if bool(bad.any()):
                i = int(bad.nonzero()[0, 0])
                v = tau.reshape(-1, self.n_tendons)[:, i]
                worst = float(v.min()) if float(v.min()) < 0 else float(v.max())
                raise ValueError(f"{name}: tension {self.spec.q_names[i]} = {worst:g} N outside [0, {float(hi_t[i]):g}] N "
                                 f"(a tendon cannot push; opt out: check_bounds=False, `tdcr fk --unbounded`)")
        if self.spec.insertion:
            ell = q[..., self.n_tendons]
            lo, hi = self.spec.insertion_range
            if bool((ell <= 0).any()) or bool((ell > self.length * (1 + 1e-9)).any()):
                raise ValueError(f"{name}: insertion must lie in (0, L = {self.length}] m (range [{lo}, {hi}])")
        return q

    @property
    def _q_box_host(self) -> tuple[list, list]:
        """``q_lower``, ``q_upper`` as host float lists (kept): for host-side steps on one
        configuration."""
        box = self._box.get("host")
        if box is None:
            box = self._box["host"] = (self.q_lower.tolist(), self.q_upper.tolist())
        return box

    def _in_box(self, q: Tensor, check_bounds: bool) -> bool:
        """Whether every row of ``q`` passes :meth:`check_q`, read on the host as Python floats:
        a small CPU ``q`` itself, a larger one (or one on a device) as its columns' minima and
        maxima (one reduction; NaN propagates into both), instead of a dozen tensor operations
        (what a single configuration's FK spent on its checks, and 90-130 us at B = 288).
        ``False`` sends :meth:`check_q` to its tensor checks, which name what is wrong."""
        box = self._box.get(check_bounds)
        if box is None:
            big, N = sys.float_info.max, self.n_tendons
            hi_t = [t.max_tension for t in self.spec.tendons]
            lo = [-1e-9 * h for h in hi_t] if check_bounds else [-big] * N
            hi = [h * (1 + 1e-9) for h in hi_t] if check_bounds else [big] * N
            if self.spec.insertion:  # (0, L]
                lo.append(5e-324)
                hi.append(self.length * (1 + 1e-9))
            if self.spec.rotation:
                lo.append(-big)
                hi.append(big)
            box = self._box[check_bounds] = tuple(zip(lo, hi))
        if q.numel() == 0:
            return True
        if q.numel() <= _HOST_CHECK and q.device.type == "cpu":
            rows = q.tolist()
            if q.ndim == 1:
                rows = [rows]
            elif q.ndim > 2:
                rows = q.reshape(-1, self.n_q).tolist()
        else:
            flat = q.detach().reshape(-1, self.n_q)
            rows = [flat.amin(0).tolist(), flat.amax(0).tolist()]
        for row in rows:
            for v, (a, b) in zip(row, box):
                if not a <= v <= b:  # NaN and inf fail too
                    return False
        return True

    # ------------------------------------------------------------------ grids
    def node_counts(self, S: int) -> tuple[int, ...]:
        """Backbone nodes per segment (:attr:`RobotSpec.segments`) for ``S`` nodes in all: each
        segment gets ``S_k − 1`` of the ``S − 1`` intervals in proportion to its material length
        (largest remainder, at least one), so every tendon termination is a node. Consecutive
        segments share their boundary node: ``Σ S_k = S + K − 1``. ``(S,)`` for one segment."""
        segs = self.spec.segments
        if len(segs) == 1:
            return (S,)
        key = ("counts", S)
        if key not in self._grid_cache:
            K = len(segs)
            if S - 1 < K:
                raise ValueError(f"n_nodes: a robot with {K} segments needs at least {K + 1} nodes, got {S}")
            share = [(b - a) / self.length * (S - 1) for a, b, _ in segs]
            n = [max(1, int(math.floor(x + 1e-9))) for x in share]
            while sum(n) < S - 1:
                n[max(range(K), key=lambda i: share[i] - n[i])] += 1
            while sum(n) > S - 1:
                n[max((i for i in range(K) if n[i] > 1), key=lambda i: n[i] - share[i])] -= 1
            self._grid_cache[key] = tuple(k + 1 for k in n)
        return self._grid_cache[key]

    def exposed_segments(self, ell: Tensor | None) -> list[tuple]:
        """Per segment (:attr:`RobotSpec.segments`): the material arc lengths ``lo, hi`` (m) where
        its exposed part begins and ends, and ``loaded`` (``(B|1, N)``, 1 for the tendons that run
        through it; ``None`` when all do). Without insertion (``ell`` None) these are the spec's
        constants. With insertion ``ell (B,)`` they are ``max(a, L − ℓ), max(b, L − ℓ)``
        ``(B,)``: a segment inside the base has zero length, and it loads the tendons with
        ``end > L − ℓ``. The one place the fast path, its sensitivities and ``fk_ode`` get the
        segments from."""
        segs = self.spec.segments
        if ell is None:
            key = ("loaded", self.dtype, self.device)
            if key not in self._grid_cache:
                self._grid_cache[key] = [None if all(m) else torch.tensor(m, dtype=self.dtype, device=self.device)[None]
                                         for _, _, m in segs]
            return [(a, b, m) for (a, b, _), m in zip(segs, self._grid_cache[key])]
        base = self.length - ell
        if len(segs) == 1:
            return [(base, torch.full_like(base, self.length), None)]
        out = []
        for a, b, _ in segs:
            lo = torch.clamp_min(base, a)
            out.append((lo, torch.clamp_min(base, b), (self._ends > lo[:, None]).to(self.dtype)))
        return out

    def _segment_grids(self, ell: Tensor | None, S: int, n_colloc: int) -> list["_SegmentGrid"]:
        """The strain-solve points of every segment and their map to its half-step integration
        grid (:class:`_SegmentGrid`). Without insertion they are the same for every configuration
        (``B|1 = 1``) and kept. With insertion a segment spans its exposed part
        (:meth:`exposed_segments`; one inside the base has its nodes at the base)."""
        L = self.length
        segs = self.spec.segments
        single = len(segs) == 1
        kw = dict(dtype=self.dtype, device=self.device)
        out = []
        fixed_segs = self.exposed_segments(None)
        exposed = None if ell is None or single else self.exposed_segments(ell)
        base = None if exposed is None else L - ell
        for k, ((a, b, loaded), Sk) in enumerate(zip(fixed_segs, self.node_counts(S))):
            G = 2 * Sk - 1
            nc = n_colloc if 0 < n_colloc < G else 0
            key = (k, Sk, nc, self.dtype, self.device)
            if key not in self._grid_cache:
                if nc:
                    frac = torch.tensor(lobatto_points(nc), **kw)
                    M = torch.tensor(interp_matrix(nc, np.linspace(0.0, 1.0, G)), **kw)
                    w = torch.tensor(clenshaw_curtis_weights(nc), **kw)
                else:
                    frac, M, w = torch.linspace(0, 1, G, **kw), None, None
                lin = torch.linspace(0, 1, Sk, **kw)
                sp = (a + frac * (b - a))[None] if k else (frac * b)[None]
                nodes = sp[:, ::2] if M is None else (a + lin * (b - a))[None]
                fixed = _SegmentGrid(torch.full((1,), (b - a) / (Sk - 1), **kw), sp, sp, M, w, Sk, nodes, nodes, loaded)
                self._grid_cache[key] = (frac, lin, fixed)
            frac, lin, fixed = self._grid_cache[key]
            if ell is None:
                out.append(fixed)
                continue
            if single:  # the whole exposed backbone
                s = ell[:, None] * frac
                sigma = (L - ell)[:, None] + s
                h = ell / (Sk - 1)
                lb = h * (Sk - 1)
                s_nodes = s[:, ::2] if fixed.M is None else lb[:, None] * lin
                sig_nodes = sigma[:, ::2] if fixed.M is None else (L - lb)[:, None] + s_nodes
                out.append(_SegmentGrid(h, s, sigma, fixed.M, fixed.w, Sk, s_nodes, sig_nodes, None))
                continue
            lo, hi, mask = exposed[k]
            length = hi - lo
            start = lo - base  # exposed arc length where the segment begins (B,)
            s = start[:, None] + length[:, None] * frac
            h = length / (Sk - 1)
            s_nodes = s[:, ::2] if fixed.M is None else start[:, None] + length[:, None] * lin
            out.append(_SegmentGrid(h, s, base[:, None] + s, fixed.M, fixed.w, Sk, s_nodes, base[:, None] + s_nodes,
                                    mask))
        return out

    def _routing(self, backend: Backend, ell: Tensor | None, grid: "_SegmentGrid", k: int, n_colloc: int
                 ) -> list[Tensor]:
        """The routing at segment ``k``'s solve points in the kernels' layout
        (:func:`routing_soa`). Without insertion it is the same for every configuration: computed
        once per grid by the reference routing (:func:`tdcr_torch.robot.routing.routing`) and
        kept; with insertion it depends on ``ℓ`` and is the backend's (differentiable in ``ℓ``)."""
        if ell is not None:
            return backend.routing(self.theta_c, self.dist_c, grid.sigma)
        key = ("parts", k, grid.n_nodes, n_colloc, self.dtype, self.device)
        if key not in self._grid_cache:
            self._grid_cache[key] = routing_soa(*routing(self.theta_c, self.dist_c, grid.sigma))
        return self._grid_cache[key]

    # ------------------------------------------------------------------ FK
    def fk(
        self,
        q: Tensor,
        *,
        n_nodes: int | None = None,
        grad_mode: str | GradMode = "implicit",
        tol: float | None = None,
        max_iter: int = 30,
        chunk_size: int | None = None,
        n_colloc: int | None = None,
        check_bounds: bool = True,
    ) -> FKResult:
        """Forward kinematics (local-equilibrium path).

        Args:
            q: configurations ``(..., n_q)`` in the robot's dtype and device.
            n_nodes: backbone nodes ``S`` (default: the spec's ``n_nodes``).
            grad_mode: ``"implicit"`` (IFT gradients, default) or ``"unroll"`` (exact higher
                derivatives, on the eager backend), see :class:`~tdcr_torch.robot.modes.GradMode`.
            tol, max_iter: Newton tolerance on the strain correction and iteration limit.
            chunk_size: batch elements per chunk (bounds memory; default from the backend and ``S``;
                the one-call forward needs none: its work arrays are per block of 16).
            n_colloc: Chebyshev–Lobatto points at which the strains are solved (interpolated to
                the integration grid); ``0`` solves at every grid point (the reference). Default:
                the robot's ``n_colloc``.
            check_bounds: reject tensions outside ``[0, τ_max]`` (``ValueError`` naming the
                tendon); ``False`` evaluates any finite tension (research use).

        Returns:
            :class:`FKResult` with leading dims ``...``.
        """
        grad_mode = GradMode.resolve(grad_mode, "grad_mode")
        q = self.check_q(q, check_bounds=check_bounds)
        S, nc, tol = self._discretization(n_nodes, n_colloc, tol)
        batch = q.shape[:-1]
        qf = q if q.ndim == 2 else q.reshape(-1, self.n_q)
        if self._backend.fused and (not (q.requires_grad and torch.is_grad_enabled()) or grad_mode is GradMode.IMPLICIT):
            return self._fk_fused(qf, batch, S, nc, tol, max_iter)
        if chunk_size is None:
            chunk_size = max(1, self._backend.chunk_points // (2 * S - 1))
        with threads_for(qf.shape[0] * (2 * S - 1)):  # small batches: one thread (utils/threads.py)
            parts = [self._fk_flat(c, S, nc, grad_mode, tol, max_iter) for c in qf.split(chunk_size)]
        out = {}
        for k in parts[0]:
            if k == "iterations":
                out[k] = max(p[k] for p in parts)
            else:
                v = parts[0][k] if len(parts) == 1 else torch.cat([p[k] for p in parts], 0)
                out[k] = v.reshape(tuple(batch) + tuple(v.shape[1:]))
        out["converged"] = out["residual"] <= tol * 10
        return FKResult(**out)

    def _discretization(self, n_nodes: int | None, n_colloc: int | None, tol: float | None) -> tuple[int, int, float]:
        """The nodes ``S``, the solve points (0: the grid) and the Newton tolerance of an FK, from
        its arguments and the robot's defaults; one-line ``ValueError`` naming a bad one."""
        S = int(self.spec.backbone.n_nodes if n_nodes is None else n_nodes)
        if S < 2:
            raise ValueError(f"n_nodes: must be >= 2, got {S}")
        nc = self.n_colloc if n_colloc is None else int(n_colloc)
        if nc == 1 or nc < 0:
            raise ValueError(f"n_colloc: must be 0 (no collocation) or >= 2, got {nc}")
        if nc >= 2 * S - 1:
            nc = 0
        if tol is None:
            tol = 1e-12 if self.dtype == torch.float64 else 1e-5
        return S, nc, tol

    @property
    def backend(self) -> Backend:
        """The :class:`~tdcr_torch.robot.backends.Backend` FK runs on (``backend="auto"``
        resolved for the robot's current dtype and device; ``.name`` is its registry name)."""
        return self._backend

    def _apply(self, fn, recurse=True):
        """``.to()``, ``.double()``, ...: the backend is resolved again for the new dtype and device."""
        out = super()._apply(fn, recurse)
        self._backend = resolve_backend(self.backend_request, self.dtype, self.device, self.n_tendons)
        self._plans = {}
        self._box = {}
        return out

    def _fk_flat(self, q: Tensor, S: int, n_colloc: int, grad_mode: GradMode, tol: float, max_iter: int) -> dict:
        """FK of configurations ``q (B, n_q)``: every stage on the backend (the eager one for
        recorded higher derivatives, :meth:`Backend.for_graph`), segment by segment from the base
        (one segment unless tendons end before the tip). Each segment solves the strains with
        the tensions of the tendons that run through it (the others' set to zero, which is
        exactly their absence from the equilibrium), and its pose chain starts at the frame the
        previous one ended in; the strains jump at a termination, so no chain or quadrature
        crosses one."""
        B = q.shape[0]
        tau, ell, beta = self.split_q(q)
        be = self._backend.for_graph(torch.is_grad_enabled() and q.requires_grad, grad_mode)
        R = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3) if beta is None else rot_z(beta)
        p = None
        cols: dict[str, list[Tensor]] = {k: [] for k in ("R", "p", "x", "s", "sigma")}
        lengths = bb_len = step = None
        iterations = 0
        for k, g in enumerate(self._segment_grids(ell, S, n_colloc)):
            parts = self._routing(be, ell, g, k, n_colloc)
            tk = tau if g.loaded is None else tau * g.loaded
            xs, st, it = be.strain_solve(tk, parts, self.kse, self.kbt, tol, max_iter, grad_mode)  # (6, B, P)
            P = xs.shape[2]
            Sk = g.n_nodes
            if g.M is None:  # (6, P, B) batch last, one copy; nodes and midpoints are strided views
                xt = xs.transpose(1, 2).contiguous()
                nodes, mids = xt[:, ::2], xt[:, 1::2]
            else:  # (6, K, B) batch last for the segment kernel: (Mn @ Xc) per strain component
                Mn, Mm = self._node_mid_maps(g.M)
                xb = xs.permute(2, 0, 1).reshape(P, 6 * B)
                nodes = (Mn @ xb).reshape(Sk, 6, B).transpose(0, 1)
                mids = (Mm @ xb).reshape(Sk - 1, 6, B).transpose(0, 1)  # strided views: read in place by the kernel
            Rs, ps = be.pose_chain(nodes, mids, g.h, R)
            if p is not None:
                ps = ps + p[:, None]
            R, p = Rs[:, -1], ps[:, -1]
            na, nv = be.tendon_speeds(xs, parts)
            lk, bk = self._lengths(na, nv, g.w, g.h.expand(B)[:, None], Sk)
            if g.loaded is not None:
                lk = lk * g.loaded
            lengths, bb_len = (lk, bk) if lengths is None else (lengths + lk, bb_len + bk)
            step = st if step is None else torch.maximum(step, st)
            iterations = max(iterations, it)
            first = 1 if k else 0  # the boundary node is the previous segment's (the proximal limit)
            cols["R"].append(Rs[:, first:])
            cols["p"].append(ps[:, first:])
            cols["x"].append(nodes[:, first:])  # (6, S_k, B): joined in this layout, then viewed as (B, S, 6)
            cols["s"].append(g.s_nodes[:, first:])
            cols["sigma"].append(g.sigma_nodes[:, first:])
        cat = {k: _join(v) for k, v in cols.items()}
        ps, x = cat["p"], cat["x"].permute(2, 1, 0)
        return dict(
            tip=ps[:, -1], positions=ps, rotations=cat["R"],
            s=cat["s"].expand(B, S), sigma=cat["sigma"].expand(B, S),
            v=x[..., :3], u=x[..., 3:],
            tendon_lengths=lengths, backbone_length=bb_len,
            residual=step, iterations=iterations,
        )

    def _fk_fused(self, qf: Tensor, batch: tuple, S: int, n_colloc: int, tol: float, max_iter: int,
                  jacobian: bool = False):
        """FK of ``qf (B, n_q)`` recording no graph, by the backend's one-call forward
        (:meth:`~tdcr_torch.robot.backends.Backend.fk_forward`) from :meth:`_fused_plan`; with
        ``jacobian`` also the tip Jacobian ``(..., 3, n_q)`` from the same call (returns
        ``(FKResult, J)``). A single configuration's FK is mostly this function's own overhead:
        it does as few tensor operations as it can."""
        B = qf.shape[0]
        layout, consts, s_c, sig_c = self._plan(S, n_colloc)
        ins = self.spec.insertion
        out = list(self._backend.fk_forward(qf, layout, consts, self.n_tendons, S, ins, tol, max_iter,
                                            self._backend.fk_threads(B, 2 * S - 1), jacobian))
        tip = out.pop()  # the tip as an output of its own (recording a graph), else None: the last node's view
        J = out.pop()
        return self._fused_result(out, tip, J, batch, B, S, s_c, sig_c, jacobian)

    def _fused_result(self, out: list, tip, J, batch: tuple, B: int, S: int, s_c: Tensor, sig_c: Tensor,
                      jacobian: bool):
        """The :class:`FKResult` (and with ``jacobian`` the Jacobian) of a one-call forward's
        outputs ``out`` (rotations to the most Newton iterations, :meth:`Backend.fk_forward`)."""
        ins = self.spec.insertion
        if not ins:
            out[7:9] = (s_c, sig_c) if B == 1 else (s_c.expand(B, S), sig_c.expand(B, S))
        if len(batch) != 1:
            out[:9] = [t.reshape(tuple(batch) + t.shape[1:]) for t in out[:9]]
            tip = None if tip is None else tip.reshape(tuple(batch) + (3,))
        Rs, ps, x, lengths, bb, step, conv, s, sigma, iters = out
        res = FKResult(tip=ps.select(-2, -1) if tip is None else tip, positions=ps, rotations=Rs, s=s, sigma=sigma,
                       v=x.narrow(-1, 0, 3),
                       u=x.narrow(-1, 3, 3), tendon_lengths=lengths, backbone_length=bb, residual=step,
                       converged=conv, iterations=int(iters))
        if jacobian:
            return res, (J if len(batch) == 1 else J.reshape(tuple(batch) + J.shape[1:]))
        return res

    def _lm_one_native(self, x: Tensor, q: Tensor, start, tol: float, max_iter: int, lam0: float, n_nodes):
        """One target's LM solve in one native call (:meth:`Backend.lm_one`), for
        :func:`tdcr_torch.robot.ik._lm_one`: its returns (``q, tip, err, iters, J, fresh, fk``),
        or ``None`` where the backend has none, the robot is not float64 on the CPU, or the call
        declined (an exactly singular step: the caller's loop reports it)."""
        plan = self._lm_plan(n_nodes)
        if plan is None:
            return None
        layout, consts, s_c, sig_c, S, fk_tol = plan
        out = self._backend.lm_one(layout, consts, self.n_tendons, S, self.spec.insertion, fk_tol, 30, x, q, start,
                                   self.q_lower, self.q_upper, self.spec.rotation, tol, max_iter, lam0)
        if out is None:
            return None
        q, tip, J, err, iters, fk = out
        if fk is not None:
            fk = self._fused_result(list(fk), None, None, (1,), 1, S, s_c, sig_c, False)
        return q, tip, err, iters, J, torch.ones(1, dtype=torch.bool), fk

    def _lm_batch_native(self, x: Tensor, q: Tensor, start, tol: float, max_iter: int, lam0: float, n_nodes,
                         keep: bool):
        """A batch of targets' LM solves in one native call (:meth:`Backend.lm_batch`), for
        :func:`tdcr_torch.robot.ik._lm`: its returns (``q, tip, err, iters, J, fresh, fk``; ``J``
        is the one at every returned ``q``, ``fk`` the :class:`FKResult` at them with ``keep``,
        else ``None``), or ``None`` where the backend has none, the robot is not float64 on the
        CPU, or the call declined (an exactly singular step: the caller's loop reports it)."""
        plan = self._lm_plan(n_nodes)
        if plan is None:
            return None
        layout, consts, s_c, sig_c, S, fk_tol = plan
        B = x.shape[0]
        out = self._backend.lm_batch(layout, consts, self.n_tendons, S, self.spec.insertion, fk_tol, 30, x, q, start,
                                     self.q_lower, self.q_upper, self.spec.rotation, tol, max_iter, lam0, keep)
        if out is None:
            return None
        q, tip, J, err, iters, fk = out
        if fk is not None:
            fk = self._fused_result(fk, None, None, (B,), B, S, s_c, sig_c, False)
        return q, tip, err, iters, J, torch.ones(B, dtype=torch.bool), fk

    def _lm_plan(self, n_nodes):
        """The one-call forward's plan, nodes and Newton tolerance for the native LM solves
        (``layout, consts, s_c, sig_c, S, fk_tol``), or ``None`` where they do not apply (no
        one-call forward, not float64, not on the CPU)."""
        if not self._backend.fused or self.dtype != torch.float64 or self.device.type != "cpu":
            return None
        S, nc, fk_tol = self._discretization(n_nodes, None, None)
        return (*self._plan(S, nc), S, fk_tol)

    def fk_and_tip_jacobian(self, q: Tensor, *, n_nodes: int | None = None) -> tuple[FKResult, Tensor] | None:
        """FK of ``q (..., n_q)`` and its tip Jacobian by forward sensitivities
        ``(..., 3, n_q)`` (:func:`tdcr_torch.robot.sensitivity.tip_jacobian_sensitivity`) in one
        native call, where the backend has one (``fused``); ``None`` otherwise. No graph."""
        if not self._backend.fused:
            return None
        q = self.check_q(q)
        S, nc, tol = self._discretization(n_nodes, None, None)
        qf = q if q.ndim == 2 else q.reshape(-1, self.n_q)
        return self._fk_fused(qf.detach(), q.shape[:-1], S, nc, tol, 30, jacobian=True)

    def fk_vjp(self, q: Tensor, *, n_nodes: int | None = None):
        """FK of ``q (B, n_q)`` and the pullback of its node positions, ``torch.func.vjp``'s form:
        ``(FKResult, pullback)`` with ``pullback(gp (B, S, 3)) -> (B, n_q)`` the cotangent of ``q``
        for the positions' cotangent ``gp`` (the gradient of ``Σ gp · positions``). On a backend
        with the one-call forward (``fused``) its operator's forward and backward are called
        eagerly, without the autograd engine, the same C calls and so the same gradient to the
        last bit as autograd through :meth:`fk` (a single configuration's gradient is otherwise
        mostly the engine's and the dispatcher's overhead); elsewhere through autograd. No bounds
        check; the result records no graph on the fused path."""
        if q.ndim != 2 or q.shape[-1] != self.n_q:
            raise ValueError(f"q: expected (B, {self.n_q}), got {tuple(q.shape)}")
        q = q.detach().to(dtype=self.dtype, device=self.device)
        S, nc, tol = self._discretization(n_nodes, None, None)
        if self._backend.fused:
            layout, consts, s_c, sig_c = self._plan(S, nc)
            got = self._backend.fk_vjp(q, layout, consts, self.n_tendons, S, self.spec.insertion, tol, 30,
                                       self._backend.fk_threads(q.shape[0], 2 * S - 1))
            if got is not None:
                out, pullback = got
                return self._fused_result(out, None, None, (q.shape[0],), q.shape[0], S, s_c, sig_c, False), pullback
        qg = q.requires_grad_(True)
        with torch.enable_grad():
            res = self.fk(qg, n_nodes=n_nodes, check_bounds=False)

        def pullback(gp: Tensor) -> Tensor:
            return torch.autograd.grad(res.positions, qg, gp, retain_graph=True)[0]

        return res, pullback

    def _plan(self, S: int, n_colloc: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`_fused_plan` for ``S`` nodes and ``n_colloc`` solve points, built on first use and
        kept for the robot's dtype and device."""
        plan = self._plans.get((S, n_colloc))
        if plan is None:
            plan = self._plans[(S, n_colloc)] = self._fused_plan(S, n_colloc)
        return plan

    def _fused_plan(self, S: int, n_colloc: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """What the one-call forward (``csrc/fk.c``) reads, for ``S`` nodes and ``n_colloc``
        solve points: ``layout`` (int64: a header, then one record per segment of offsets into
        ``consts``) and ``consts`` (the stiffnesses, ``L``, the tendon ends, the routing
        polynomials and per segment its solve-point fractions, node fractions, interpolation
        matrix (and its transpose), quadrature weights, shared routing and loaded tendons: the same grids as
        :meth:`_segment_grids`), and the nodes' ``s``, ``σ`` ``(1, S)`` without insertion.
        Built once per grid and kept."""
        key = ("fused", S, n_colloc, self.dtype, self.device)
        if key in self._grid_cache:
            return self._grid_cache[key]
        pool: list[Tensor] = []
        size = 0

        def put(t) -> int:
            nonlocal size
            t = torch.as_tensor(t, dtype=self.dtype).reshape(-1).cpu()
            pool.append(t)
            size += t.numel()
            return size - t.numel()

        put(self.kse), put(self.kbt), put([self.length])
        KC = max(self.theta_c.shape[1], self.dist_c.shape[1])
        pad = torch.nn.functional.pad
        head = [self.n_tendons, KC, len(self.spec.segments), S, int(self.spec.insertion), int(self.spec.rotation),
                self.n_q, put(self._ends), put(pad(self.theta_c, (0, KC - self.theta_c.shape[1]))),
                put(pad(self.dist_c, (0, KC - self.dist_c.shape[1]))), 0, 0, 0, 0]
        recs, s_nodes, sig_nodes = [], [], []
        o0 = 0
        for k, (g, (a, b, _)) in enumerate(zip(self._segment_grids(None, S, n_colloc), self.spec.segments)):
            Sk = g.n_nodes
            G = 2 * Sk - 1
            nc = n_colloc if 0 < n_colloc < G else 0
            frac, lin, _ = self._grid_cache[(k, Sk, nc, self.dtype, self.device)]
            P = frac.numel()
            parts = self._routing(self._backend, None, g, k, n_colloc)
            node_parts = routing_soa(*routing(self.theta_c, self.dist_c, g.sigma_nodes))  # for the tip Jacobian
            recs.append([P, G, Sk, o0, -1 if g.M is None else put(g.M), -1 if g.w is None else put(g.w), put(frac),
                         put(lin), put(torch.stack([c.reshape(-1, P) for c in parts])),
                         -1 if g.loaded is None else put(g.loaded), put([a]), put([b]), put(g.h),
                         put(torch.stack([c.reshape(-1, Sk) for c in node_parts])), head[13],
                         -1 if g.M is None else put(g.M.T.contiguous())])
            head[10], head[11], head[12] = max(head[10], P, Sk), max(head[11], G), head[12] + Sk
            head[13] += P
            first = 1 if k else 0
            s_nodes.append(g.s_nodes[:, first:])
            sig_nodes.append(g.sigma_nodes[:, first:])
            o0 += Sk - 1
        layout = torch.tensor(head + [v for r in recs for v in r], dtype=torch.int64)
        plan = (layout, torch.cat(pool), torch.cat(s_nodes, 1), torch.cat(sig_nodes, 1))
        self._grid_cache[key] = plan
        return plan

    def _node_mid_maps(self, M: Tensor) -> tuple[Tensor, Tensor]:
        """Rows of the interpolation matrix at the nodes and at the segment midpoints."""
        return M[::2].contiguous(), M[1::2].contiguous()

    def _lengths(self, na, nv, w, hb, S: int):
        """A segment's share of the tendon lengths ``(B, N)`` and of the backbone length
        ``(B,)`` from the integrands ``|ṗ_i| (N, B, P)`` and ``|v| (B, P)``: Simpson on the grid,
        Clenshaw–Curtis on the collocation points; ``hb (B, 1)`` the node spacing."""
        if w is None:  # Simpson on the grid
            simpson = (na[..., 0:-1:2] + 4 * na[..., 1::2] + na[..., 2::2]).sum(-1).T * (hb / 6)
            bb_len = (nv[:, 0:-1:2] + 4 * nv[:, 1::2] + nv[:, 2::2]).sum(1) * (hb[:, 0] / 6)
            return simpson, bb_len
        lb = hb * (S - 1)  # exposed length of the segment = (S-1) h
        return (na @ w).T * lb, (nv @ w) * lb[:, 0]

    def forward(self, q: Tensor) -> Tensor:
        """Tip position ``(..., 3)`` for configurations ``(..., n_q)``."""
        return self.fk(q).tip

    def extra_repr(self) -> str:
        return f"name={self.spec.name!r}, n_tendons={self.n_tendons}, n_q={self.n_q}, dtype={self.dtype}"
