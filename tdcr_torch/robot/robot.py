"""The tendon robot as a torch module: batched, differentiable forward kinematics.

Fast path (``TendonRobot.fk``): the body-frame strains solve a local equilibrium at every arc
length (:mod:`tdcr_torch.robot.statics`), all points at once (at every integration point, or at
``n_colloc`` Chebyshev points and interpolated, :mod:`tdcr_torch.robot.collocation`); the pose
then follows from
``p' = R v, R' = R û`` by exact SE(3) exponentials of a fourth-order Magnus expansion on the
node grid (:func:`tdcr_torch.robot.lie.magnus4_simpson`). Constant strains (a straight tendon) are
integrated exactly. The full Rucker ODE reference path, which also takes tip loads, is
:func:`tdcr_torch.robot.cosserat_ode.fk_ode`.

Without an autograd graph the solve and the pose integration run as fused kernels by default
(C on the CPU, :mod:`tdcr_torch.robot.native`; see ``TendonRobot``'s ``compile``); with one, or
with ``compile=False``, as the eager torch ops above (the reference, and the source of all
gradients).

Frames and units: base frame at the origin with the backbone along +z (rotated about z by ``β``
when rotation is enabled); metres, newtons, radians.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

import numpy as np

from ..utils.threads import threads_for
from .collocation import clenshaw_curtis_weights, interp_matrix, lobatto_points
from . import kernels, native
from .lie import compose_chain, magnus4_simpson, rot_z, se3_exp, wrap_angle
from .routing import poly_coeffs, routing
from .spec import RobotSpec, load_robot
from .statics import solve_strains

__all__ = ["FKResult", "TendonRobot"]


@dataclass
class FKResult:
    """Forward-kinematics output. ``...`` is the batch shape of ``q``; ``S`` nodes; ``N`` tendons.

    Attributes:
        tip: tip position ``(..., 3)`` (m).
        positions: backbone node positions ``(..., S, 3)`` (m), ``positions[..., 0, :] = 0``.
        rotations: node frames ``(..., S, 3, 3)`` (columns: body axes in the base frame).
        s: exposed arc length of the nodes, ``(..., S)`` (m), from 0 at the base to ``ℓ``.
        sigma: material coordinate of the nodes ``σ = L − ℓ + s``, ``(..., S)`` (m).
        v, u: body-frame linear and angular strains at the nodes, ``(..., S, 3)`` (1, 1/m).
        tendon_lengths: length of each tendon's path over the exposed backbone ``(..., N)`` (m).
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
        compile: bool | str = "auto",
    ):
        """``n_colloc`` overrides the spec's ``backbone.n_colloc`` (strain-solve points).

        ``compile`` chooses fused kernels for the gradient-free parts of FK (the Newton
        iterations, the routing, the pose integration and the length integrands when no gradient
        is recorded) and for the IK's strain sensitivities; gradients always come from the eager
        path, and results agree with it to 1e-13 (float64).

        * ``"auto"`` (default): the C kernels of :mod:`tdcr_torch.robot.native` on the CPU when
          they build (system C compiler, about 1.3 s per dtype on first use, then cached on
          disk), eager torch otherwise (no C compiler, or the robot on another device).
        * ``True``: the C kernels on the CPU (if they cannot be built: a warning and
          TorchInductor's), TorchInductor's on other devices.
        * ``"inductor"``: always the ``torch.compile``'d kernels of :mod:`tdcr_torch.robot.kernels`
          (first calls compile: about 40–60 s per dtype with an empty TorchInductor cache, 4–8 s
          with a warm one, on a 2-core CPU).
        * ``False``: eager torch only (the reference path)."""
        super().__init__()
        if compile not in (False, True, "auto", "inductor"):
            raise ValueError(f"compile: expected False, True, 'auto' or 'inductor', got {compile!r}")
        if not isinstance(spec, RobotSpec):
            spec = load_robot(spec)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        dev_type = torch.device(device or "cpu").type
        if compile is True or compile == "inductor":
            native_ok = compile is True and dev_type == "cpu" and native.available(dtype, spec.n_tendons)
            if not native_ok and not kernels.compile_available(dev_type):
                raise ValueError("compile: needs a C compiler (cc/gcc/clang) for the native CPU kernels, or "
                                 "g++/clang++ (CPU) / triton (CUDA) for TorchInductor's; use compile=False")
        self.compile_mode = compile
        self.spec = spec
        bb = spec.backbone
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("theta_c", poly_coeffs([t.theta for t in spec.tendons], **kw), persistent=False)
        self.register_buffer("dist_c", poly_coeffs([t.distance for t in spec.tendons], **kw), persistent=False)
        self.register_buffer("kse", torch.tensor(bb.stiffness_se, **kw), persistent=False)
        self.register_buffer("kbt", torch.tensor(bb.stiffness_bt, **kw), persistent=False)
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

    # ------------------------------------------------------------------ grids
    def _grid(self, ell: Tensor | None, S: int, n_colloc: int, with_routing: bool = True):
        """Strain-solve points and their map to the half-step integration grid.

        Returns ``h (B|1,)`` segment length, ``s, sigma (B|1, P)`` exposed/material arc length of
        the solve points, ``r, rd (B|1, P, N, 3)`` routing there, ``M (2S−1, P)`` or ``None``
        (interpolation to the integration grid; ``None`` when the solve points *are* the grid) and
        ``w (P,)`` or ``None`` (Clenshaw–Curtis weights on ``[0, 1]``).
        """
        L = self.length
        G = 2 * S - 1
        colloc = 0 < n_colloc < G
        key = (S, n_colloc if colloc else 0, self.dtype, self.device)
        if key not in self._grid_cache:
            kw = dict(dtype=self.dtype, device=self.device)
            if colloc:
                frac = torch.tensor(lobatto_points(n_colloc), **kw)
                M = torch.tensor(interp_matrix(n_colloc, np.linspace(0.0, 1.0, G)), **kw)
                w = torch.tensor(clenshaw_curtis_weights(n_colloc), **kw)
            else:
                frac, M, w = torch.linspace(0, 1, G, **kw), None, None
            sp = (frac * L)[None]
            r, rd = routing(self.theta_c, self.dist_c, sp)
            fixed = (torch.full((1,), L / (S - 1), **kw), sp, sp, r, rd)
            self._grid_cache[key] = (frac, M, w, fixed)
        frac, M, w, fixed = self._grid_cache[key]
        if ell is None:
            return (*fixed, M, w)
        s = ell[:, None] * frac  # exposed arc length
        sigma = (L - ell)[:, None] + s
        r, rd = routing(self.theta_c, self.dist_c, sigma) if with_routing else (None, None)
        return ell / (S - 1), s, sigma, r, rd, M, w

    # ------------------------------------------------------------------ FK
    def fk(
        self,
        q: Tensor,
        *,
        n_nodes: int | None = None,
        grad_mode: str = "implicit",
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
                derivatives), see :mod:`tdcr_torch.robot.statics`.
            tol, max_iter: Newton tolerance on the strain correction and iteration limit.
            chunk_size: batch elements per chunk (bounds memory; default chosen from ``S``).
            n_colloc: Chebyshev–Lobatto points at which the strains are solved (interpolated to
                the integration grid); ``0`` solves at every grid point (the reference). Default:
                the robot's ``n_colloc``.
            check_bounds: reject tensions outside ``[0, τ_max]`` (``ValueError`` naming the
                tendon); ``False`` evaluates any finite tension (research use).

        Returns:
            :class:`FKResult` with leading dims ``...``.
        """
        q = self.check_q(q, check_bounds=check_bounds)
        S = int(self.spec.backbone.n_nodes if n_nodes is None else n_nodes)
        if S < 2:
            raise ValueError(f"n_nodes: must be >= 2, got {S}")
        nc = self.n_colloc if n_colloc is None else int(n_colloc)
        if nc == 1 or nc < 0:
            raise ValueError(f"n_colloc: must be 0 (no collocation) or >= 2, got {nc}")
        if nc >= 2 * S - 1:
            nc = 0
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.n_q)
        if chunk_size is None:  # fused kernels keep no large intermediates: bigger chunks
            chunk_size = max(1, (2**20 if self.fused else 16384) // (2 * S - 1))
        with threads_for(qf.shape[0] * (2 * S - 1)):  # small batches: one thread (utils/threads.py)
            parts = [self._fk_flat(c, S, nc, grad_mode, tol, max_iter) for c in qf.split(chunk_size)]
        out = {}
        for k in parts[0]:
            if k == "iterations":
                out[k] = max(p[k] for p in parts)
            else:
                v = parts[0][k] if len(parts) == 1 else torch.cat([p[k] for p in parts], 0)
                out[k] = v.reshape(tuple(batch) + tuple(v.shape[1:]))
        tol_eff = tol if tol is not None else (1e-12 if self.dtype == torch.float64 else 1e-5)
        out["converged"] = out["residual"] <= tol_eff * 10
        return FKResult(**out)

    def _fk_flat(self, q: Tensor, S: int, n_colloc: int, grad_mode: str, tol, max_iter) -> dict:
        B = q.shape[0]
        tau, ell, beta = self.split_q(q)
        fused = self.fused
        use_c = fused and self.uses_native  # the C kernels (else TorchInductor's, or eager)
        # C kernels, no graph, per-configuration routing: built by the C kernel in its layout
        native_routing = ell is not None and use_c and not (torch.is_grad_enabled() and q.requires_grad)
        h, s_pts, sigma, r, rd, M, w = self._grid(ell, S, n_colloc, with_routing=not native_routing)
        if native_routing:
            parts = native.routing_soa(self.theta_c, self.dist_c, sigma)
        else:
            parts = kernels.routing_soa(r, rd)  # kernel layout, shared by the solve and the lengths
        sol = solve_strains(tau, r, rd, self.kse, self.kbt, tol=tol, max_iter=max_iter, grad_mode=grad_mode,
                            step_fn=kernels.compiled("newton_step") if fused and not use_c else None,
                            solve_fn=native.newton_solve if use_c else None, routing_parts=parts)
        Xc = sol.x  # (B, P, 6) at the solve points
        hb = h.expand(B)[:, None]
        if fused and not (torch.is_grad_enabled() and (Xc.requires_grad or q.requires_grad)):
            return self._fk_fused_tail(sol, s_pts, sigma, parts, M, w, hb, beta, S, use_c)
        X = Xc if M is None else M @ Xc  # (B, 2S-1, 6) on the integration grid
        Rj, tj = se3_exp(*magnus4_simpson(X[:, 0:-1:2], X[:, 1::2], X[:, 2::2], hb))  # (B, S-1, 3, 3), (B, S-1, 3)
        if beta is None:
            R0 = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3)
        else:
            R0 = rot_z(beta)
        Rs, ps = compose_chain(R0, Rj, tj)
        na, nv = kernels.tendon_speeds(Xc.permute(2, 0, 1), *parts)
        simpson, bb_len, s_nodes, sig_nodes = self._lengths(na, nv, s_pts, sigma, w, hb, S)
        nodes = X[:, ::2]
        return dict(
            tip=ps[:, -1],
            positions=ps,
            rotations=Rs,
            s=s_nodes.expand(B, S),
            sigma=sig_nodes.expand(B, S),
            v=nodes[..., :3],
            u=nodes[..., 3:],
            tendon_lengths=simpson,
            backbone_length=bb_len,
            residual=sol.step,
            iterations=sol.iterations,
        )

    @property
    def uses_native(self) -> bool:
        """Whether the fused kernels are the C ones (:mod:`tdcr_torch.robot.native`: ``compile``
        ``True`` or ``"auto"``, the robot on the CPU, and they build here)."""
        return (self.compile_mode in (True, "auto") and self.device.type == "cpu"
                and native.available(self.dtype, self.n_tendons))

    @property
    def fused(self) -> bool:
        """Whether FK uses fused kernels (C or TorchInductor, see ``compile``) for its
        gradient-free parts, on the robot's current device."""
        if self.compile_mode == "auto":
            return self.uses_native
        return bool(self.compile_mode)

    def _fk_fused_tail(self, sol, s_pts, sigma, parts, M, w, hb, beta, S: int, use_c: bool) -> dict:
        """Gradient-free remainder of :meth:`_fk_flat` with compiled kernels (same outputs)."""
        Xc = sol.x
        B = Xc.shape[0]
        xs = Xc.permute(2, 0, 1)  # (6, B, P)
        P = xs.shape[-1]
        if M is None:  # (6, P, B) batch last, one copy; nodes and midpoints are strided views
            xt = xs.transpose(1, 2).contiguous()
            nodes, mids = xt[:, ::2], xt[:, 1::2]
        else:  # (6, K, B) batch last for the segment kernel: (Mn @ Xc) per strain component
            Mn, Mm = self._node_mid_maps(M)
            xt = Xc.permute(1, 2, 0).reshape(P, 6 * B)
            nodes = (Mn @ xt).reshape(S, 6, B).transpose(0, 1)
            mids = (Mm @ xt).reshape(S - 1, 6, B).transpose(0, 1)  # strided views: read in place by the kernel
        R0 = torch.eye(3, dtype=Xc.dtype, device=Xc.device).expand(B, 3, 3) if beta is None else rot_z(beta)
        if use_c:
            Rs, ps = native.pose_chain(nodes, mids, hb[:, 0], R0)
            na, nv = native.tendon_speeds(xs, *parts)
        else:
            Rs, ps = kernels.pose_chain(nodes[:, :-1].contiguous(), mids.contiguous(), nodes[:, 1:].contiguous(),
                                        hb.T, R0, exp_fn=kernels.compiled("segment_exp"))
            na, nv = kernels.compiled("tendon_speeds")(xs.contiguous(), *parts)
        lengths, bb_len, s_nodes, sig_nodes = self._lengths(na, nv, s_pts, sigma, w, hb, S)
        nodes_aos = nodes.permute(2, 1, 0)
        return dict(
            tip=ps[:, -1], positions=ps, rotations=Rs,
            s=s_nodes.expand(B, S), sigma=sig_nodes.expand(B, S),
            v=nodes_aos[..., :3], u=nodes_aos[..., 3:],
            tendon_lengths=lengths, backbone_length=bb_len,
            residual=sol.step, iterations=sol.iterations,
        )

    def _node_mid_maps(self, M: Tensor) -> tuple[Tensor, Tensor]:
        """Rows of the interpolation matrix at the nodes and at the segment midpoints."""
        return M[::2].contiguous(), M[1::2].contiguous()

    def _lengths(self, na, nv, s_pts, sigma, w, hb, S: int):
        """Tendon lengths ``(B, N)``, backbone length ``(B,)`` and node arc lengths from the
        integrands ``|ṗ_i| (N, B, P)`` and ``|v| (B, P)``: Simpson on the grid, Clenshaw–Curtis
        on the collocation points."""
        if w is None:  # Simpson on the grid
            simpson = (na[..., 0:-1:2] + 4 * na[..., 1::2] + na[..., 2::2]).sum(-1).T * (hb / 6)
            bb_len = (nv[:, 0:-1:2] + 4 * nv[:, 1::2] + nv[:, 2::2]).sum(1) * (hb[:, 0] / 6)
            return simpson, bb_len, s_pts[:, ::2], sigma[:, ::2]
        lb = hb * (S - 1)  # exposed length = (S-1) h
        simpson = (na @ w).T * lb
        bb_len = (nv @ w) * lb[:, 0]
        s_nodes = lb * torch.linspace(0, 1, S, dtype=na.dtype, device=na.device)
        sig_nodes = (self.length - lb) + s_nodes
        return simpson, bb_len, s_nodes, sig_nodes

    def forward(self, q: Tensor) -> Tensor:
        """Tip position ``(..., 3)`` for configurations ``(..., n_q)``."""
        return self.fk(q).tip

    def extra_repr(self) -> str:
        return f"name={self.spec.name!r}, n_tendons={self.n_tendons}, n_q={self.n_q}, dtype={self.dtype}"
