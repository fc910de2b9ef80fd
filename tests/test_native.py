"""C kernels (tdcr_torch.robot._fused.native, used by TendonRobot(backend="c") on the CPU) against the
torch references: each kernel alone, then the whole FK and the IK's sensitivity Jacobian."""

import math
from pathlib import Path

import pytest
import torch

from tdcr_torch.robot import TendonRobot, statics
from tdcr_torch.robot._fused import inductor as kernels, native
from tdcr_torch.robot.lie import compose_chain, magnus4_simpson, se3_exp, so3_exp
from tdcr_torch.robot.routing import poly_coeffs, routing
from tdcr_torch.utils import cbuild

from conftest import ROOT, assert_fused_fk_matches_eager, graph_names, random_q

pytestmark = pytest.mark.skipif(not native.available(torch.float64), reason="no C compiler for the native kernels")


def _strain_problem(robot, B, seed, S=21):
    q = random_q(robot, B, seed=seed)
    tau, ell, _ = robot.split_q(q)
    r, rd = routing(robot.theta_c, robot.dist_c, robot._segment_grids(ell, S, 0)[0].sigma)
    x = statics.linear_strain_guess(tau, r, robot.kse, robot.kbt)
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)
    return tau, r, rd, x


@pytest.mark.parametrize("name", ["plane", "pleural"])  # shared routing / per-configuration routing
def test_native_newton_step_equals_reference(name, request):
    """x − J⁻¹F with the component-wise residual/Jacobian and a LAPACK solve, to 1e-12 relative;
    the step size as defined by kernels.newton_step; the input is updated in place."""
    robot = request.getfixturevalue(name)
    tau, r, rd, x = _strain_problem(robot, 37, seed=3)
    F, J, _ = statics._residual_and_jacobian(x, tau, r, rd, robot.kse, robot.kbt)
    ref = x - torch.linalg.solve(J, F[..., None])[..., 0]
    xs = x.permute(2, 0, 1).contiguous()
    out, step = native.newton_step(xs, tau.T[..., None].contiguous(), *kernels.routing_soa(r, rd), robot.kse, robot.kbt)
    assert out.data_ptr() == xs.data_ptr()
    out = out.permute(1, 2, 0)
    scale = ref.abs().amax((-1, -2)).clamp_min(1.0)
    assert ((out - ref).abs().amax((-1, -2)) / scale).max() < 1e-12
    want = (ref - x).abs().amax((-1, -2)) / scale
    assert torch.allclose(step, want, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", ["plane", "pleural"])
def test_native_newton_solve_equals_repeated_steps(name, request):
    """The in-kernel iterations (each configuration to its own tolerance) reach the strains of
    repeated single steps to 1e-14 relative, report per-configuration iterations and steps below
    the tolerance, and stop at max_iter."""
    robot = request.getfixturevalue(name)
    tau, r, rd, x = _strain_problem(robot, 23, seed=7)
    parts, ts = kernels.routing_soa(r, rd), tau.T[..., None].contiguous()
    xs = x.permute(2, 0, 1).contiguous()
    ref = xs.clone()
    for _ in range(8):
        ref, _ = native.newton_step(ref, ts, *parts, robot.kse, robot.kbt)
    got, step, its = native.newton_solve(xs.clone(), ts, *parts, robot.kse, robot.kbt, tol=1e-12, max_iter=30)
    scale = ref.abs().amax((0, 2)).clamp_min(1.0)
    assert ((got - ref).abs().amax((0, 2)) / scale).max() < 1e-14
    assert bool((step < 1e-12).all()) and its.dtype == torch.int64 and 2 <= int(its.min()) <= int(its.max()) <= 8
    _, step2, its2 = native.newton_solve(xs.clone(), ts, *parts, robot.kse, robot.kbt, tol=1e-12, max_iter=2)
    assert bool((its2 == 2).all()) and bool((step2 > 1e-12).any())


def test_native_newton_step_reports_nan(plane):
    """A non-finite strain makes that configuration's step NaN (so the solve is not 'converged'),
    the others are unaffected."""
    tau, r, rd, x = _strain_problem(plane, 5, seed=4)
    x[2, 3, 0] = float("nan")
    xs = x.permute(2, 0, 1).contiguous()
    _, step = native.newton_step(xs, tau.T[..., None].contiguous(), *kernels.routing_soa(r, rd), plane.kse, plane.kbt)
    assert torch.isnan(step[2]) and bool(torch.isfinite(step[[0, 1, 3, 4]]).all())


@pytest.mark.parametrize("name", ["plane", "pleural"])
def test_native_strain_tangents_and_speeds_equal_reference(name, request):
    robot = request.getfixturevalue(name)
    tau, r, rd, x = _strain_problem(robot, 9, seed=5)
    parts = kernels.routing_soa(r, rd)
    ref = statics.strain_tangents(x, tau, r, rd, robot.kse, robot.kbt)  # (B, P, 6, N), LAPACK solve
    got = native.strain_tangents(x.permute(2, 0, 1).contiguous(), tau.T.contiguous(), *parts, robot.kse, robot.kbt)
    got = got.permute(2, 3, 1, 0)  # (N, 6, B, P) -> (B, P, 6, N)
    assert (got - ref).abs().max() <= 1e-12 * ref.abs().max()
    na, nv = native.tendon_speeds(x.permute(2, 0, 1).contiguous(), *parts)
    na_ref, _ = statics.tendon_tangents(x, r, rd)
    assert (na.permute(1, 2, 0) - na_ref[..., 0]).abs().max() < 1e-15
    assert (nv - x[..., :3].norm(dim=-1)).abs().max() < 1e-15


def test_native_routing_equals_reference():
    """General polynomials (cubic θ, quadratic D, different orders): r and ṙ to 1e-15 m."""
    th = poly_coeffs([(0.3, 20.0, -50.0, 400.0), (1.0,), (-1.5, -50.0)], dtype=torch.float64)
    dist = poly_coeffs([(0.01, -0.01, 0.05), (0.0025,), (0.003, 0.001)], dtype=torch.float64)
    s = torch.rand(6, 33, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 0.2
    r, rd = routing(th, dist, s)
    want = kernels.routing_soa(r, rd)
    got = native.routing_soa(th, dist, s)
    for a, b in zip(got, want):
        assert a.shape == b.shape and (a - b).abs().max() < 1e-15


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_native_routing_angles_over_chunks_and_past_the_reduction(dtype):
    """The kernel's vectorized sin/cos against torch's on the same (rounded) inputs, over 150
    points (three of its 64-point chunks) and angles from 0 to 3e6 rad (past 1e6 the kernel uses
    libm): r, ṙ and the backward in s, each within 8 units of its dtype's rounding of the
    component's largest value."""
    th = poly_coeffs([(0.3, 20.0, -50.0, 400.0), (2.0, 3e7), (-1.5, -50.0)], dtype=dtype)
    dist = poly_coeffs([(0.01, -0.01, 0.05), (0.0025,), (0.003, 0.001)], dtype=dtype)
    s = (torch.rand(3, 150, generator=torch.Generator().manual_seed(7), dtype=torch.float64) * 0.1).to(dtype)
    assert (th[1, 1] * s).abs().max() > 2e6  # the second tendon's angles pass the reduction's range
    th64, dist64, s64 = th.double(), dist.double(), s.double()
    want = kernels.routing_soa(*routing(th64, dist64, s64))
    got = native.routing_soa(th, dist, s)
    eps = torch.finfo(dtype).eps
    for a, b in zip(got, want):
        assert a.shape == b.shape and ((a.double() - b).abs().amax(-1) <= 8 * eps * b.abs().amax(-1)).all()
    g = torch.randn(4, 3, 3, 150, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    sr = s64.clone().requires_grad_(True)
    ref = torch.autograd.grad((torch.stack(kernels.routing_soa(*routing(th64, dist64, sr))) * g).sum(), sr)[0]
    gs = native.routing_backward(th, dist, s, g.to(dtype))
    assert ((gs.double() - ref).abs().max() <= 8 * eps * ref.abs().max()).item()


@pytest.mark.parametrize("scale", [1.0, 150.0])  # 150: most segments take the sin/cos branch (θ² ≥ 1/4)
@pytest.mark.parametrize("B", [1, 5, 70])  # below, at and above the kernel's block of 32
def test_native_pose_chain_equals_magnus_and_compose_chain(B, scale):
    g = torch.Generator().manual_seed(B)
    K = 12
    x = torch.randn(B, 2 * K + 1, 6, generator=g, dtype=torch.float64) * scale
    x[..., 2] += 1
    h = 0.002 + 0.01 * torch.rand(B, 1, generator=g, dtype=torch.float64)
    R0 = so3_exp(torch.randn(B, 3, generator=g, dtype=torch.float64))
    Rj, tj = se3_exp(*magnus4_simpson(x[:, 0:-1:2], x[:, 1::2], x[:, 2::2], h))
    theta = (x[:, 1::2, 3:] * h[..., None]).norm(dim=-1)
    Rref, pref = compose_chain(R0, Rj, tj, scan_below=0)
    soa = x.permute(2, 1, 0)  # (6, 2K+1, B): strided views, batch index contiguous after the copy below
    xt = soa.contiguous()
    for R0_, hh in ((R0, h[:, 0]), (torch.eye(3, dtype=torch.float64).expand(B, 3, 3), h[:1, 0].expand(B))):
        if R0_ is not R0:  # shared base frame and segment length: stride-0 arguments
            Rj2, tj2 = se3_exp(*magnus4_simpson(x[:, 0:-1:2], x[:, 1::2], x[:, 2::2], hh[:, None]))
            Rref, pref = compose_chain(R0_, Rj2, tj2, scan_below=0)
        R, p = native.pose_chain(xt[:, ::2], xt[:, 1::2], hh, R0_)
        assert R.shape == (B, K + 1, 3, 3) and p.shape == (B, K + 1, 3)
        assert (R - Rref).abs().max() < 1e-13 and (p - pref).abs().max() < 1e-13 * max(1.0, float(pref.abs().max()))
    if scale > 1:
        assert float((theta**2 >= 0.25).float().mean()) > 0.5


def test_native_exp_series_switch_is_continuous():
    """The Taylor series (θ² < 1/4) and the sin/cos branch meet at θ = 1/2 to 1e-16."""
    B = 2
    for th in (0.5 - 1e-9, 0.5 + 1e-9):
        u = torch.tensor([[0.0, th, 0.0]], dtype=torch.float64)
        x = torch.zeros(B, 3, 6, dtype=torch.float64)
        x[..., 3:] = u
        h = torch.ones(B, dtype=torch.float64)
        xt = x.permute(2, 1, 0).contiguous()
        R, p = native.pose_chain(xt[:, ::2], xt[:, 1::2], h, torch.eye(3, dtype=torch.float64).expand(B, 3, 3))
        # exact: rotation about y by θ, translation of the zero v is 0
        assert abs(float(R[0, 1, 0, 0]) - math.cos(th)) < 2e-16
        assert abs(float(R[0, 1, 0, 2]) - math.sin(th)) < 2e-16


@pytest.mark.parametrize("robot_file,dtype,tol", [
    ("paper_plane", torch.float64, 1e-13),
    ("paper_pleural", torch.float64, 1e-13),
    ("paper_plane", torch.float32, 2e-6),
    ("paper_pleural", torch.float32, 2e-6),
    ("rao2021_two_segment", torch.float64, 1e-13),
    # float32 on the benchmark robot: 80 pose steps of up to 0.1 rad each (rotations agree to 2.6e-6)
    ("rao2021_two_segment", torch.float32, 5e-6),
])
def test_native_fk_equals_eager_fk(robot_file, dtype, tol):
    """backend="c" on the CPU (the C kernels) gives the eager FK's results: every output field,
    float64 to 1e-13 (m, 1/m, relative to max(1, |x|)), float32 to 2e-6; the IK's sensitivity
    Jacobian agrees too, and so do the gradients of every output through the operators'
    backward passes (tdcr_torch.robot._fused.ops)."""
    fast = assert_fused_fk_matches_eager(robot_file, dtype, tol, backend="c")
    assert fast.backend.name == "c"


def test_default_robot_uses_native_kernels():
    """backend="auto" (the default) takes the C kernels on the CPU; backend="eager" is eager."""
    path = ROOT / "configs/robots/paper_plane.yaml"
    auto, eager = TendonRobot(path), TendonRobot(path, backend="eager")
    assert auto.backend_request == "auto" and auto.backend.name == "c"
    assert eager.backend.name == "eager"
    q = random_q(eager, 16, seed=11)
    with torch.no_grad():
        assert (auto.fk(q).positions - eager.fk(q).positions).abs().max() < 1e-15


def test_native_build_is_cached_and_atomic(tmp_path, monkeypatch):
    """A build goes to $TDCR_CACHE_DIR/native under a content key; a second build reuses it; no
    temporary files are left behind."""
    monkeypatch.setenv("TDCR_CACHE_DIR", str(tmp_path))
    src = Path(native.__file__).with_name("csrc") / "pose_chain.c"
    a = cbuild.build(src, {"REAL": "double"})
    mtime = a.stat().st_mtime_ns
    b = cbuild.build(src, {"REAL": "double"})
    assert a == b and b.stat().st_mtime_ns == mtime and a.parent == tmp_path / "native"
    assert [p.name for p in a.parent.iterdir()] == [a.name]


def test_native_bad_input_named():
    x = torch.zeros(6, 2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="native newton_solve: routing shapes"):
        native.newton_step(x, torch.zeros(2, 2, 1, dtype=torch.float64), *[torch.zeros(2, 1, 4, dtype=torch.float64)] * 4,
                           torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="float32/float64 CPU"):
        native.tendon_speeds(x.float(), *[torch.zeros(2, 1, 3, dtype=torch.float64)] * 4)
    with pytest.raises(ValueError, match="backend: expected"):
        TendonRobot(ROOT / "configs/robots/paper_plane.yaml", backend="fast")


# ----------------------------------------------------------------------------- the one-call forward
_FIELDS = ("tip", "positions", "rotations", "s", "sigma", "v", "u", "tendon_lengths", "backbone_length", "residual")


def _stages(robot, q, **kw):
    """The same FK by the per-stage operators (what an FK with a graph runs)."""
    robot.backend.fused = False
    try:
        with torch.no_grad():
            return robot.fk(q, **kw)
    finally:
        del robot.backend.fused


def _multisegment_with_insertion():
    from tdcr_torch.robot.spec import robot_from_dict

    return TendonRobot(robot_from_dict(dict(
        backbone=dict(length=0.3, outer_radius=0.0008, youngs_modulus=54e9, poisson_ratio=0.3, n_nodes=61, n_colloc=9),
        tendons=[dict(theta=[0.0], distance=[0.01], max_tension=10, end=0.13),
                 dict(theta=[2.1], distance=[0.01], max_tension=10, end=0.13),
                 dict(theta=[1.571, 10.0], distance=[0.01], max_tension=10, end=0.22),
                 dict(theta=[-1.571, -10.0], distance=[0.01, -0.01], max_tension=10),
                 dict(theta=[3.0], distance=[0.01], max_tension=10)],
        insertion=dict(enabled=True, min=0.05, max=0.3), rotation=dict(enabled=True))))


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural", "rao2021_two_segment", "multi_insertion"])
@pytest.mark.parametrize("kw", [{}, {"n_colloc": 0}, {"n_nodes": 23}])
def test_one_call_forward_equals_the_stages(name, kw):
    """An FK without a graph is one native call (tdcr::fk_forward, csrc/fk.c); it gives the
    per-stage operators' results field by field (1e-13 relative to max(1, |x|)), the same
    convergence flags and iterations, for full and partial blocks of 16 configurations, with
    collocation and on the grid, one and two segments, insertion hiding terminations."""
    robot = _multisegment_with_insertion() if name == "multi_insertion" else TendonRobot(name)
    assert robot.backend.fused
    for B in (1, 16, 37):
        q = random_q(robot, B, seed=B, frac=0.6)
        if name == "multi_insertion":
            q[: B // 2, 5] = 0.06 + 0.1 * torch.rand(B // 2, generator=torch.Generator().manual_seed(B),
                                                     dtype=torch.float64)
        with torch.no_grad():
            a = robot.fk(q, **kw)
        b = _stages(robot, q, **kw)
        for f in _FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.shape == y.shape and x.dtype == y.dtype, f
            assert (x - y).abs().max() <= 1e-13 * max(1.0, float(y.abs().max())), f
        assert torch.equal(a.converged, b.converged) and bool(a.converged.all())
        assert a.iterations == b.iterations


def test_one_call_forward_batch_shapes_threads_and_limits():
    """Any batch shape (a single configuration, (2, 3, n_q), an empty batch); the same results
    bitwise on one thread and on two (the blocks are independent); a Newton limit too small to
    converge reports it as the stages do; a graph runs the stages (with their backward)."""
    robot = TendonRobot("paper_pleural")
    q = random_q(robot, 6, seed=4)
    with torch.no_grad():
        flat = robot.fk(q)
        one = robot.fk(q[2])
        grid = robot.fk(q.reshape(2, 3, -1))
        empty = robot.fk(q[:0])
    assert one.tip.shape == (3,) and one.positions.shape == flat.positions.shape[1:] and one.residual.shape == ()
    assert torch.equal(one.positions, flat.positions[2]) and torch.equal(one.s, flat.s[2])
    assert grid.rotations.shape == (2, 3) + flat.rotations.shape[1:] and grid.converged.shape == (2, 3)
    assert torch.equal(grid.u.reshape(flat.u.shape), flat.u)
    assert empty.tip.shape == (0, 3) and empty.tendon_lengths.shape == (0, 3)
    big = random_q(robot, 300, seed=5)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        with torch.no_grad():
            a = robot.fk(big)
        torch.set_num_threads(2)
        with torch.no_grad():
            b = robot.fk(big)
    finally:
        torch.set_num_threads(threads)
    for f in _FIELDS:
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    with torch.no_grad():
        lim = robot.fk(big[:20], max_iter=1)
    ref = _stages(robot, big[:20], max_iter=1)
    assert not bool(lim.converged.any()) and torch.equal(lim.converged, ref.converged) and lim.iterations == 1
    assert torch.allclose(lim.residual, ref.residual, rtol=1e-12, atol=0)
    qg = q.clone().requires_grad_(True)
    res = robot.fk(qg)
    assert res.tip.grad_fn is not None and torch.autograd.grad(res.tip.sum(), qg)[0].abs().max() > 0


def test_one_call_forward_operator():
    """tdcr::fk_forward is a registered operator with its autograd formula: torch.library.opcheck
    of schema, fake and autograd registration, with and without a graph; gradcheck of the FK
    through it (central differences); torch.compile traces it (an FK inside a compiled
    function equals the eager one)."""
    from tdcr_torch.robot._fused import ops  # noqa: F401

    robot = TendonRobot("rao2021_two_segment")
    layout, consts, _, _ = robot._fused_plan(81, robot.n_colloc)
    q = random_q(robot, 5, seed=1, frac=0.5)
    for jacobian, save in ((False, False), (True, False), (False, True)):
        args = (q.clone().requires_grad_(save), layout, consts, robot.n_tendons, 81, False, 1e-12, 30, 1, jacobian,
                save)
        torch.library.opcheck(torch.ops.tdcr.fk_forward.default, args,
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    out = torch.ops.tdcr.fk_forward(q, layout, consts, robot.n_tendons, 81, False, 1e-12, 30, 1, True, False)
    assert out[1].shape == (5, 81, 3) and out[6].dtype == torch.bool and int(out[9]) >= 1
    assert out[10].shape == (5, 3, 6)
    plane = TendonRobot("paper_plane")
    qg = random_q(plane, 2, seed=3, frac=0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: (plane.fk(x).tip, plane.fk(x).tendon_lengths), (qg,), eps=1e-6,
                                    atol=1e-8, rtol=1e-5)
    pleural = TendonRobot("paper_pleural")  # insertion and rotation: the ell paths of the backward
    qp = random_q(pleural, 2, seed=4, frac=0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: (pleural.fk(x).tip, pleural.fk(x).tendon_lengths, pleural.fk(x).sigma),
                                    (qp,), eps=1e-6, atol=1e-7, rtol=1e-5)

    def tip(qq):
        with torch.no_grad():
            return robot.fk(qq).tip

    compiled = torch.compile(tip, backend="aot_eager")
    assert torch.equal(compiled(q), tip(q))


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural", "rao2021_two_segment", "multi_rotation",
                                  "multi_insertion", "paper_plane_f32"])
def test_one_call_backward_equals_the_stages(name):
    """With an implicit-gradient graph an FK records one operator (tdcr::fk_forward) whose
    backward is one C call (tdcr::fk_backward): the gradient of a random functional of every
    differentiable output (the nodes' arc lengths included, which depend on the insertion)
    equals the per-stage operators' to 1e-12 relative (float32: 1e-4), with collocation and on
    the grid, one and two segments, base rotation, insertion hiding terminations."""
    from tdcr_torch.robot.spec import robot_from_dict

    dtype = torch.float32 if name.endswith("f32") else torch.float64
    if name == "multi_rotation":
        spec = _multisegment_with_insertion().spec
        robot = TendonRobot(robot_from_dict({**spec.to_dict(), "insertion": {"enabled": False}}))
    elif name == "multi_insertion":
        robot = _multisegment_with_insertion()
    else:
        robot = TendonRobot(name.removesuffix("_f32"), dtype=dtype)
    fields = ("tip", "positions", "rotations", "v", "u", "tendon_lengths", "backbone_length", "s", "sigma")
    for kw in ({}, {"n_colloc": 0}):
        q = random_q(robot, 19, seed=6, frac=0.5)
        if name == "multi_insertion":  # some terminations inside the base
            q[:8, 5] = 0.06 + 0.1 * torch.rand(8, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        qa = q.clone().requires_grad_(True)
        a = robot.fk(qa, **kw)
        g = torch.Generator().manual_seed(1)
        w = {f: torch.randn(getattr(a, f).shape, generator=g, dtype=torch.float64).to(dtype) for f in fields}
        (ga,) = torch.autograd.grad(sum((getattr(a, f) * w[f]).sum() for f in fields), qa)
        robot.backend.fused = False
        try:
            qb = q.clone().requires_grad_(True)
            b = robot.fk(qb, **kw)
            (gb,) = torch.autograd.grad(sum((getattr(b, f) * w[f]).sum() for f in fields), qb)
        finally:
            del robot.backend.fused
        tol = 1e-12 if dtype == torch.float64 else 1e-4
        assert (ga - gb).abs().max() <= tol * float(gb.abs().max()), kw
    names = graph_names(a.tip)
    assert any("fk_forward" in n for n in names), names


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural", "multi_insertion", "paper_plane_f32"])
def test_fk_vjp_is_autograd_through_the_operator(name):
    """TendonRobot.fk_vjp: the FK without a graph and the pullback of its node positions. On the
    C backend its forward and backward are the operator's own C calls, so the result and the
    gradient of a random functional of the positions are autograd's through ``robot.fk`` to the
    last bit; with the backend's one-call forward off (the stages, through autograd) the same
    to 1e-12 relative (float32: 1e-4); the positions and the pullback keep no graph."""
    dtype = torch.float32 if name.endswith("f32") else torch.float64
    robot = _multisegment_with_insertion() if name == "multi_insertion" else TendonRobot(name.removesuffix("_f32"),
                                                                                        dtype=dtype)
    for B in (1, 19):
        q = random_q(robot, B, seed=B, frac=0.5)
        gp = torch.randn(B, robot.spec.backbone.n_nodes, 3, generator=torch.Generator().manual_seed(B),
                         dtype=torch.float64).to(dtype)
        res, pullback = robot.fk_vjp(q)
        g = pullback(gp)
        assert not res.positions.requires_grad and not g.requires_grad
        qa = q.clone().requires_grad_(True)
        a = robot.fk(qa, check_bounds=False)
        (ga,) = torch.autograd.grad(a.positions, qa, gp)
        assert torch.equal(res.positions, a.positions.detach()) and torch.equal(res.tip, a.tip.detach())
        assert torch.equal(g, ga), (g - ga).abs().max()
        robot.backend.fused = False
        try:
            res_s, pull_s = robot.fk_vjp(q)
            gs = pull_s(gp)
        finally:
            del robot.backend.fused
        tol = 1e-12 if dtype == torch.float64 else 1e-4
        assert (gs - g).abs().max() <= tol * float(g.abs().max()), B
        assert (res_s.positions - res.positions).abs().max() <= (1e-12 if dtype == torch.float64 else 1e-5)
    with pytest.raises(ValueError, match="q: expected"):
        robot.fk_vjp(q[0])
