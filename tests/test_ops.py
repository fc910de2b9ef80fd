"""The C kernels as torch operators (tdcr_torch.robot._fused.ops): schema, fake tensors, autograd
registration and AOT tracing (torch.library.opcheck), gradients against finite differences
(float64), and torch.compile over them. The FK built from them is checked field by field and
gradient by gradient against the eager FK in test_native.py (assert_fused_fk_matches_eager)."""

import pytest
import torch

from tdcr_torch.robot import TendonRobot
from tdcr_torch.robot._fused import native
from conftest import graph_names

pytestmark = pytest.mark.skipif(not native.available(torch.float64), reason="no C compiler for the native kernels")


def _inputs(name: str, B: int = 3, S: int = 7, seed: int = 0):
    """Tensions, per-configuration routing and solved strains for a small grid of ``name``."""
    from tdcr_torch.robot._fused import inductor as kernels, ops
    from tdcr_torch.robot.lie import rot_z
    from tdcr_torch.robot.routing import routing

    r = TendonRobot(name)
    g = torch.Generator().manual_seed(seed)
    q = r.q_lower + (r.q_upper - r.q_lower) * (0.1 + 0.6 * torch.rand(B, r.n_q, generator=g, dtype=torch.float64))
    tau, ell, beta = r.split_q(q)
    P, L = 2 * S - 1, r.length
    ellv = ell if ell is not None else torch.full((B,), L, dtype=torch.float64)
    sigma = (L - ellv)[:, None] + ellv[:, None] * torch.linspace(0, 1, P, dtype=torch.float64)
    parts = kernels.routing_soa(*routing(r.theta_c, r.dist_c, sigma))
    x = ops.strain_solve(tau, *parts, r.kse, r.kbt, None, 1e-14, 60)[0]
    nodes = x[:, :, ::2].transpose(1, 2).contiguous()
    mids = x[:, :, 1::2].transpose(1, 2).contiguous()
    R0 = rot_z(beta) if beta is not None else torch.eye(3, dtype=torch.float64).expand(B, 3, 3).contiguous()
    return r, tau, sigma, parts, x, nodes, mids, ellv / (S - 1), R0


def _req(*ts):
    return [t.detach().clone().requires_grad_(True) for t in ts]


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural"])
def test_opcheck(name):
    r, tau, sigma, parts, x, nodes, mids, h, R0 = _inputs(name)
    checks = {
        "strain_solve": (torch.ops.tdcr.strain_solve, (*_req(tau, *parts), r.kse, r.kbt, None, 1e-13, 50)),
        "pose_chain": (torch.ops.tdcr.pose_chain, tuple(_req(nodes, mids, h, R0))),
        "routing": (torch.ops.tdcr.routing, (r.theta_c, r.dist_c, *_req(sigma))),
        "tendon_speeds": (torch.ops.tdcr.tendon_speeds, tuple(_req(x, *parts))),
        "strain_adjoint": (torch.ops.tdcr.strain_adjoint, (x, tau, *parts, r.kse, r.kbt, torch.ones_like(x), True)),
    }
    for op_name, (op, args) in checks.items():
        res = torch.library.opcheck(op, args)
        assert all(v == "SUCCESS" for v in res.values()), (op_name, res)


def _check_grad(f, inputs, rtol=1e-6):
    """Reverse-mode gradient of ``sum(w * f(inputs))`` against central differences (float64),
    relative to the largest derivative."""
    outs = f(*inputs)
    outs = outs if isinstance(outs, tuple) else (outs,)
    g = torch.Generator().manual_seed(1)
    ws = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs]

    def scalar(*a):
        o = f(*a)
        o = o if isinstance(o, tuple) else (o,)
        return sum((w * y).sum() for w, y in zip(ws, o))

    grads = torch.autograd.grad(scalar(*inputs), inputs)
    for k, (inp, gr) in enumerate(zip(inputs, grads)):
        base = inp.detach()
        h = 1e-7 * max(1.0, float(base.abs().max()))
        fd = torch.zeros_like(base).reshape(-1)
        for i in range(base.numel()):
            e = torch.zeros_like(base).reshape(-1)
            e[i] = h
            args = [x.detach() for x in inputs]
            args[k] = base + e.reshape(base.shape)
            up = scalar(*args)
            args[k] = base - e.reshape(base.shape)
            fd[i] = (up - scalar(*args)) / (2 * h)
        err = float((gr.reshape(-1) - fd).abs().max())
        assert err <= rtol * max(1e-12, float(fd.abs().max())), (k, err, float(fd.abs().max()))


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural"])
def test_operator_gradients_match_finite_differences(name):
    r, tau, sigma, parts, x, nodes, mids, h, R0 = _inputs(name, B=2, S=5)
    # the solve: the implicit function theorem, to the tensions and the routing (tight tolerance)
    _check_grad(lambda t, a, b, c, d: torch.ops.tdcr.strain_solve(t, a, b, c, d, r.kse, r.kbt, None, 1e-15, 80)[0],
                _req(tau, *parts), rtol=2e-5)
    # the pose chain: adjoint sweep plus the closed-form exponential and Magnus products
    _check_grad(lambda n, m, hh, R: torch.ops.tdcr.pose_chain(n, m, hh, R), _req(nodes, mids, h, R0))
    # one segment length for all (a robot without insertion): the gradient is summed
    _check_grad(lambda n, m, hh: torch.ops.tdcr.pose_chain(n, m, hh, R0), _req(nodes, mids, h[:1]))
    _check_grad(lambda s: torch.ops.tdcr.routing(r.theta_c, r.dist_c, s), _req(sigma))
    _check_grad(lambda xx, a, b, c, d: torch.ops.tdcr.tendon_speeds(xx, a, b, c, d), _req(x, *parts))


def test_shared_routing_gradient_is_summed_over_the_batch(plane):
    """A routing shared by the batch (N, 1, P) gets the sum of the per-configuration cotangents."""
    r, tau, sigma, parts, x, nodes, mids, h, R0 = _inputs("paper_plane", B=3, S=5)
    shared = [p[:, :1].detach().clone() for p in parts]
    a = _req(*shared)
    xa = torch.ops.tdcr.strain_solve(tau, *a, r.kse, r.kbt, None, 1e-14, 60)[0]
    b = _req(*(s.expand_as(p) for s, p in zip(shared, parts)))
    xb = torch.ops.tdcr.strain_solve(tau, *b, r.kse, r.kbt, None, 1e-14, 60)[0]
    assert torch.allclose(xa, xb, atol=1e-14)
    ga = torch.autograd.grad(xa.sum(), a)
    gb = torch.autograd.grad(xb.sum(), b)
    for u, v in zip(ga, gb):
        assert torch.allclose(u, v.sum(1, keepdim=True), rtol=1e-12, atol=1e-12)


def test_torch_compile_through_the_operators():
    """The operators trace into one graph (fake implementations) with their backward passes."""
    r, tau, sigma, parts, x, nodes, mids, h, R0 = _inputs("paper_pleural", B=4, S=6)

    def tip_loss(t, s, hh, R):
        pr = torch.ops.tdcr.routing(r.theta_c, r.dist_c, s)
        xs = torch.ops.tdcr.strain_solve(t, pr[0], pr[1], pr[2], pr[3], r.kse, r.kbt, None, 1e-13, 50)[0]
        xt = xs.transpose(1, 2).contiguous()
        Rs, ps = torch.ops.tdcr.pose_chain(xt[:, ::2], xt[:, 1::2], hh, R)
        return (ps[:, -1] ** 2).sum()

    compiled = torch.compile(tip_loss, fullgraph=True, backend="aot_eager")
    a, b = _req(tau, sigma, h, R0), _req(tau, sigma, h, R0)
    ga = torch.autograd.grad(tip_loss(*a), a)
    gb = torch.autograd.grad(compiled(*b), b)
    for u, v in zip(ga, gb):
        assert torch.allclose(u, v, rtol=1e-12, atol=1e-14)


def test_fk_backward_is_the_operators_and_float32_works():
    """With the "c" backend an FK gradient goes through the operators (no eager strain solve in
    the graph): the one-call operator (tdcr::fk_forward), or with it switched off the per-stage
    ones, which agree; float32 gradients agree with float64 ones."""
    r64 = TendonRobot("paper_pleural")
    r32 = TendonRobot("paper_pleural", dtype=torch.float32)
    g = torch.Generator().manual_seed(2)
    q = r64.q_lower + (r64.q_upper - r64.q_lower) * (0.1 + 0.8 * torch.rand(8, 5, generator=g, dtype=torch.float64))
    q64 = q.clone().requires_grad_(True)
    tip = r64.fk(q64).tip
    names = graph_names(tip)
    assert any("tdcr_fk_forward" in n for n in names) and not any("strain_solve" in n for n in names), names
    r64.backend.fused = False
    try:
        qs = q.clone().requires_grad_(True)
        tip_s = r64.fk(qs).tip
        names = graph_names(tip_s)
        assert any("tdcr_strain_solve" in n for n in names) and any("tdcr_pose_chain" in n for n in names), names
        (gs,) = torch.autograd.grad(tip_s.sum(), qs)
    finally:
        del r64.backend.fused
    (g64,) = torch.autograd.grad(tip.sum(), q64)
    assert float((gs - g64).abs().max()) < 1e-12 * float(g64.abs().max())
    q32 = q.float().requires_grad_(True)
    (g32,) = torch.autograd.grad(r32.fk(q32).tip.sum(), q32)
    assert float((g32.double() - g64).abs().max()) < 1e-3 * float(g64.abs().max())
