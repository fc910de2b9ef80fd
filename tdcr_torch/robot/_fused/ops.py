"""The C kernels of the FK as torch operators: ``torch.ops.tdcr.*``, differentiable and traceable.

:mod:`tdcr_torch.robot._fused.native` calls the C code through ``ctypes``; this module registers it with
``torch.library.custom_op`` (fake implementations for meta tensors and ``torch.compile``, autograd
formulas), so the fast path and the reference path are one computation to torch:

* ``tdcr::strain_solve(tau, rx, ry, rdx, rdy, kse, kbt, x0, tol, max_iter) -> (x, step, iters)`` —
  the Newton solve of the local equilibrium (:func:`tdcr_torch.robot._fused.native.newton_solve`).
  Backward by the implicit function theorem: ``λ = J⁻¹ x̄`` per point (``J`` is symmetric: one
  more ``LDLᵀ`` solve), then ``θ̄ = −(∂F/∂θ)ᵀ λ`` for the tensions and the routing components
  (``tdcr::strain_adjoint``, C). First derivatives only; no gradient to the initial guess.
* ``tdcr::routing(theta_c, dist_c, s) -> parts (4, N, B, P)`` — ``r_x, r_y, ṙ_x, ṙ_y`` at material
  arc lengths ``s (B, P)`` (C); backward to ``s`` (so the insertion ``ℓ`` gets its gradient) with
  ``r̈`` (C); none to the routing's coefficients.
* ``tdcr::tendon_speeds(x, rx, ry, rdx, rdy) -> (|ṗ_n| (N, B, P), |v| (B, P))`` — the length
  integrands (C), backward in C.
* ``tdcr::fk_forward(q, layout, consts, ...) -> (Rs, ps, x, lengths, bb, step, converged, s, sigma,
  iterations, J, xs)`` — the whole FK forward (and, asked for, the tip Jacobian by forward
  sensitivities) in one C call (:func:`tdcr_torch.robot._fused.native.fk_forward`); its
  backward ``tdcr::fk_backward`` is one C call too (the implicit function theorem at the saved
  strains ``xs``, first derivatives).
* ``tdcr::pose_chain(nodes, mids, h, R0) -> (Rs, ps)`` — Magnus steps, SE(3) exponentials and
  their composition (:func:`tdcr_torch.robot._fused.native.pose_chain`). Backward: the adjoint sweep of
  the composition from the tip (``tdcr::pose_chain_adjoint``, C), then the exponential's and the
  Magnus step's vector–Jacobian products in closed form, in one C pass (``tdcr::pose_chain_backward``).

Layouts are the kernels' (structure of arrays, see :mod:`tdcr_torch.robot._fused.native`): strains
``(6, B, P)``, tensions ``(B, N)``, routing components ``(N, B|1, P)``; pose-chain strains
``(6, K+1, B)`` at the nodes and ``(6, K, B)`` at the segment midpoints, ``h (B|1,)``,
``R0 (B, 3, 3)``; outputs ``Rs (B, K+1, 3, 3)``, ``ps (B, K+1, 3)``. CPU, float32/float64.

The eager torch FK (:mod:`tdcr_torch.robot.statics`, :mod:`tdcr_torch.robot.lie`) stays the
reference and the path for second derivatives (``grad_mode="unroll"``).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from . import native
from ..statics import linear_strain_guess_soa

__all__ = ["strain_solve", "pose_chain", "routing", "tendon_speeds", "fk_forward"]  # called as torch.ops.tdcr.*


def _routing_cotangents(grs: list[Tensor], rx: Tensor, B: int, want: bool) -> list[Tensor]:
    """Per-point routing cotangents ``(N, B, P)`` shaped like the routing: summed over the batch
    for a routing shared by it ``(N, 1, P)``; zeros when not wanted."""
    if not want:
        return [torch.zeros_like(rx) for _ in range(4)]
    return [g.sum(1, keepdim=True) if rx.shape[1] == 1 and B > 1 else g for g in grs]


# ---------------------------------------------------------------------- strain solve
@torch.library.custom_op("tdcr::strain_solve", mutates_args=(), device_types="cpu")
def strain_solve(tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor, kse: Tensor, kbt: Tensor,
                 x0: Optional[Tensor], tol: float, max_iter: int) -> tuple[Tensor, Tensor, Tensor]:
    """Strains ``x (6, B, P)`` solving the local equilibrium for tensions ``tau (B, N)`` and routing
    ``(N, B|1, P)``, from ``x0 (6, B, P)`` or the linear guess; ``step (B,)`` the last relative
    Newton correction, ``iters (B,)`` (int64) the iterations done."""
    xs = linear_strain_guess_soa(tau, rx, ry, kse, kbt) if x0 is None else x0.clone(
        memory_format=torch.contiguous_format)
    x, step, iters = native.newton_solve(xs, tau.T.contiguous(), rx, ry, rdx, rdy, kse, kbt, tol=tol,
                                         max_iter=max_iter)
    return x, step, iters


@strain_solve.register_fake
def _(tau, rx, ry, rdx, rdy, kse, kbt, x0, tol, max_iter):
    B, P = tau.shape[0], rx.shape[-1]
    return tau.new_empty(6, B, P), tau.new_empty(B), tau.new_empty(B, dtype=torch.int64)


@torch.library.custom_op("tdcr::strain_adjoint", mutates_args=(), device_types="cpu")
def strain_adjoint(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor, kse: Tensor,
                   kbt: Tensor, gx: Tensor, want_routing: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Cotangents of ``tau (B, N)`` and of the routing components (shaped like ``rx``; zeros
    unless ``want_routing``) from the cotangent ``gx (6, B, P)`` of a solution ``x``."""
    B = x.shape[1]
    gtau, grs = native.strain_adjoint(x.contiguous(), tau.T.contiguous(), rx, ry, rdx, rdy, kse, kbt,
                                      gx.contiguous(), want_routing)
    gtau = gtau.sum(-1).T.contiguous()  # (N, B, P) -> (B, N)
    return (gtau, *_routing_cotangents(grs, rx, B, want_routing))


@strain_adjoint.register_fake
def _(x, tau, rx, ry, rdx, rdy, kse, kbt, gx, want_routing):
    return (torch.empty_like(tau), torch.empty_like(rx), torch.empty_like(ry), torch.empty_like(rdx),
            torch.empty_like(rdy))


def _strain_setup(ctx, inputs, output):
    tau, rx, ry, rdx, rdy, kse, kbt, _x0, _tol, _max_iter = inputs
    ctx.save_for_backward(output[0], tau, rx, ry, rdx, rdy, kse, kbt)
    ctx.want_routing = any(ctx.needs_input_grad[1:5])


def _strain_backward(ctx, gx, _gstep, _giters):
    x, tau, rx, ry, rdx, rdy, kse, kbt = ctx.saved_tensors
    if gx is None:
        gx = torch.zeros_like(x)
    gtau, grx, gry, grdx, grdy = torch.ops.tdcr.strain_adjoint(x, tau, rx, ry, rdx, rdy, kse, kbt, gx,
                                                              ctx.want_routing)
    g = (grx, gry, grdx, grdy) if ctx.want_routing else (None,) * 4
    return gtau, *g, None, None, None, None, None


strain_solve.register_autograd(_strain_backward, setup_context=_strain_setup)


# ---------------------------------------------------------------------- routing, lengths
@torch.library.custom_op("tdcr::routing", mutates_args=(), device_types="cpu")
def routing(theta_c: Tensor, dist_c: Tensor, s: Tensor) -> Tensor:
    """``[r_x, r_y, ṙ_x, ṙ_y]`` stacked ``(4, N, B, P)`` at material arc lengths ``s (B, P)`` (m)
    from the ``(N, K)`` polynomial coefficients of ``θ(σ)`` and ``D(σ)``."""
    return torch.stack(native.routing_soa(theta_c, dist_c, s))


@routing.register_fake
def _(theta_c, dist_c, s):
    return s.new_empty(4, theta_c.shape[0], *s.shape)


def _routing_setup(ctx, inputs, output):
    theta_c, dist_c, s = inputs
    ctx.save_for_backward(theta_c, dist_c, s, output)


@torch.library.custom_op("tdcr::routing_backward", mutates_args=(), device_types="cpu")
def routing_backward(theta_c: Tensor, dist_c: Tensor, s: Tensor, g: Tensor) -> Tensor:
    """Cotangent of ``s (B, P)`` from that of the stacked routing ``g (4, N, B, P)`` (C)."""
    return native.routing_backward(theta_c, dist_c, s, g)


@routing_backward.register_fake
def _(theta_c, dist_c, s, g):
    return torch.empty_like(s)


def _routing_backward(ctx, g):
    theta_c, dist_c, s, _ = ctx.saved_tensors
    return None, None, torch.ops.tdcr.routing_backward(theta_c, dist_c, s, g)


routing.register_autograd(_routing_backward, setup_context=_routing_setup)


@torch.library.custom_op("tdcr::tendon_speeds", mutates_args=(), device_types="cpu")
def tendon_speeds(x: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor) -> tuple[Tensor, Tensor]:
    """The length integrands ``|ṗ_n| (N, B, P)`` and ``|v| (B, P)`` of strains ``x (6, B, P)``."""
    return native.tendon_speeds(x, rx, ry, rdx, rdy)


@tendon_speeds.register_fake
def _(x, rx, ry, rdx, rdy):
    return x.new_empty(rx.shape[0], *x.shape[1:]), x.new_empty(x.shape[1:])


@torch.library.custom_op("tdcr::tendon_speeds_backward", mutates_args=(), device_types="cpu")
def tendon_speeds_backward(x: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor, gna: Tensor, gnv: Tensor,
                           want_routing: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Cotangents of ``x`` and (zeros unless ``want_routing``) of the routing components."""
    gx, grs = native.tendon_speeds_backward(x, rx, ry, rdx, rdy, gna, gnv, want_routing)
    return (gx, *_routing_cotangents(grs, rx, x.shape[1], want_routing))


@tendon_speeds_backward.register_fake
def _(x, rx, ry, rdx, rdy, gna, gnv, want_routing):
    return (torch.empty_like(x), torch.empty_like(rx), torch.empty_like(ry), torch.empty_like(rdx),
            torch.empty_like(rdy))


def _speeds_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)
    ctx.want_routing = any(ctx.needs_input_grad[1:5])


def _speeds_backward(ctx, gna, gnv):
    x, rx, ry, rdx, rdy = ctx.saved_tensors
    gna = torch.zeros(rx.shape[0], *x.shape[1:], dtype=x.dtype) if gna is None else gna
    gnv = torch.zeros(x.shape[1:], dtype=x.dtype) if gnv is None else gnv
    gx, *grs = torch.ops.tdcr.tendon_speeds_backward(x, rx, ry, rdx, rdy, gna, gnv, ctx.want_routing)
    return (gx, *(grs if ctx.want_routing else (None,) * 4))


tendon_speeds.register_autograd(_speeds_backward, setup_context=_speeds_setup)


# ---------------------------------------------------------------------- the whole forward
# Defined with torch.library.Library rather than custom_op: the op runs once per FK, and for a single
# configuration custom_op's Python wrapper (autograd and dynamo layers) costs about as much as the
# C computation (23 vs 6.5 us dispatch, measured); it has no autograd formula to carry.
_LIB = torch.library.Library("tdcr", "FRAGMENT")
_LIB.define("fk_forward(Tensor q, Tensor layout, Tensor consts, int n_tendons, int n_nodes, bool insertion, "
            "float tol, int max_iter, int nthreads, bool jacobian, bool save) -> (Tensor, Tensor, Tensor, Tensor, "
            "Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)")
_LIB.define("fk_backward(Tensor q, Tensor layout, Tensor consts, Tensor xs, Tensor Rs, Tensor ps, Tensor? gR, "
            "Tensor? gp, Tensor? gx, Tensor? glen, Tensor? gbb, Tensor? gs, Tensor? gsig, Tensor? gtip, "
            "int nthreads) -> Tensor")


def fk_forward(q: Tensor, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, tol: float,
               max_iter: int, nthreads: int, jacobian: bool, save: bool) -> tuple[Tensor, ...]:
    """``tdcr::fk_forward``: the FK forward of ``q (B, n_q)`` in one C call
    (:func:`tdcr_torch.robot._fused.native.fk_forward`): rotations ``(B, S, 3, 3)``, positions
    ``(B, S, 3)``, node strains ``(B, S, 6)``, tendon lengths ``(B, N)``, backbone length
    ``(B,)``, residual ``(B,)``, converged ``(B,)`` (bool), with ``insertion`` the nodes' ``s``,
    ``σ`` ``(B, S)`` (else empty), the most Newton iterations ``()`` (int64), with ``jacobian``
    the tip Jacobian by forward sensitivities ``(B, 3, n_q)``, with ``save`` the strains at the
    solve points ``(B, Σ P_k, 6)`` (else empty), and the tip position ``(B, 3)`` (the last node's,
    an output of its own: a loss on the tip passes its cotangent as it is, not as a full
    ``(B, S, 3)`` one). Differentiable in ``q`` (``save`` is then what the backward reads): the
    backward is ``tdcr::fk_backward``, one C call."""
    out = native.fk_forward(q.contiguous(), layout, consts, n_tendons, n_nodes, insertion, tol, max_iter, nthreads,
                            jacobian, save)
    e = q.new_empty(0)
    return (*out[:7], out[7] if insertion else e, out[8] if insertion else q.new_empty(0), torch.tensor(out[9]),
            out[10] if jacobian else q.new_empty(0), out[11] if save else q.new_empty(0), out[1][:, -1].clone())


_LIB.impl("fk_forward", fk_forward, "CPU")


@torch.library.register_fake("tdcr::fk_forward", lib=_LIB)
def _(q, layout, consts, n_tendons, n_nodes, insertion, tol, max_iter, nthreads, jacobian, save):
    B, S, N = q.shape[0], n_nodes, n_tendons
    sz = (B, S) if insertion else (0,)
    sp = torch.library.get_ctx().new_dynamic_size() if save else 0
    return (q.new_empty(B, S, 3, 3), q.new_empty(B, S, 3), q.new_empty(B, S, 6), q.new_empty(B, N), q.new_empty(B),
            q.new_empty(B), q.new_empty(B, dtype=torch.bool), q.new_empty(sz), q.new_empty(sz),
            q.new_empty((), dtype=torch.int64), q.new_empty((B, 3, q.shape[1]) if jacobian else (0,)),
            q.new_empty((B, sp, 6) if save else (0,)), q.new_empty(B, 3))


def fk_backward(q: Tensor, layout: Tensor, consts: Tensor, xs: Tensor, Rs: Tensor, ps: Tensor, gR: Optional[Tensor],
                gp: Optional[Tensor], gx: Optional[Tensor], glen: Optional[Tensor], gbb: Optional[Tensor],
                gs: Optional[Tensor], gsig: Optional[Tensor], gtip: Optional[Tensor], nthreads: int) -> Tensor:
    """``tdcr::fk_backward``: the cotangent of ``q`` from those of ``fk_forward``'s rotations,
    positions, node strains, tendon and backbone lengths, the nodes' arc lengths and the tip
    (``None``: zero), in one C call (:func:`tdcr_torch.robot._fused.native.fk_backward`)."""
    return native.fk_backward(q, layout, consts, xs, Rs, ps, gR, gp, gx, glen, gbb, gs, gsig, nthreads, gtip)


_LIB.impl("fk_backward", fk_backward, "CPU")


@torch.library.register_fake("tdcr::fk_backward", lib=_LIB)
def _(q, layout, consts, xs, Rs, ps, gR, gp, gx, glen, gbb, gs, gsig, gtip, nthreads):
    return torch.empty_like(q)


def _fk_setup(ctx, inputs, output):
    q, layout, consts, n_tendons, n_nodes, insertion, tol, max_iter, nthreads, jacobian, save = inputs
    if not save:
        raise RuntimeError("tdcr::fk_forward: differentiable only with save=True (the strains the backward reads)")
    ctx.save_for_backward(q, layout, consts, output[11], output[0], output[1])
    ctx.nthreads = nthreads
    ctx.set_materialize_grads(False)  # an output the loss does not use passes None, not zeros to read


def _fk_backward(ctx, gR, gp, gx, glen, gbb, _gstep, _gconv, gs, gsig, _giters, _gJ, _gxs, gtip):
    q, layout, consts, xs, Rs, ps = ctx.saved_tensors
    gq = torch.ops.tdcr.fk_backward(q, layout, consts, xs, Rs, ps, gR, gp, gx, glen, gbb, gs, gsig, gtip,
                                    ctx.nthreads)
    return (gq,) + (None,) * 10


torch.library.register_autograd("tdcr::fk_forward", _fk_backward, setup_context=_fk_setup, lib=_LIB)


# ---------------------------------------------------------------------- pose chain
@torch.library.custom_op("tdcr::pose_chain", mutates_args=(), device_types="cpu")
def pose_chain(nodes: Tensor, mids: Tensor, h: Tensor, R0: Tensor) -> tuple[Tensor, Tensor]:
    """Node rotations ``(B, K+1, 3, 3)`` and positions ``(B, K+1, 3)`` from the strains at the
    nodes ``(6, K+1, B)`` and midpoints ``(6, K, B)``, segment length ``h (B|1,)`` (m) and base
    rotation ``R0 (B, 3, 3)``."""
    return native.pose_chain(nodes, mids, h, R0)


@pose_chain.register_fake
def _(nodes, mids, h, R0):
    S, B = nodes.shape[1], nodes.shape[2]
    return nodes.new_empty(B, S, 3, 3), nodes.new_empty(B, S, 3)


@torch.library.custom_op("tdcr::pose_chain_backward", mutates_args=(), device_types="cpu")
def pose_chain_backward(nodes: Tensor, mids: Tensor, h: Tensor, Rs: Tensor, ps: Tensor, gR: Optional[Tensor],
                        gp: Optional[Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Cotangents of ``nodes``, ``mids``, ``h`` and ``R0`` from those of the node poses (``None``: zero)
    (:func:`tdcr_torch.robot._fused.native.pose_chain_backward`: the composition's reverse sweep and
    each segment's exponential and Magnus step in closed form, one C pass)."""
    return native.pose_chain_backward(nodes, mids, h, Rs, ps, gR, gp)


@pose_chain_backward.register_fake
def _(nodes, mids, h, Rs, ps, gR, gp):
    _, S, B = nodes.shape
    return (nodes.new_empty(6, S, B), nodes.new_empty(6, S - 1, B), torch.empty_like(h), nodes.new_empty(B, 3, 3))


def _pose_setup(ctx, inputs, output):
    nodes, mids, h, R0 = inputs
    ctx.save_for_backward(nodes, mids, h, *output)


def _pose_backward(ctx, gR, gp):
    nodes, mids, h, Rs, ps = ctx.saved_tensors
    return torch.ops.tdcr.pose_chain_backward(nodes, mids, h, Rs, ps, gR, gp)


pose_chain.register_autograd(_pose_backward, setup_context=_pose_setup)
