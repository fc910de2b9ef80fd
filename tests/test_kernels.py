"""Fused FK kernels (tdcr_torch.robot._fused.inductor): eager values against the reference forms, and the
TorchInductor-compiled FK (TendonRobot(backend="inductor")) against the eager FK. The C kernels
(backend="c" on the CPU) are tested in test_native.py."""

import pytest
import torch

from tdcr_torch.robot.routing import routing
from tdcr_torch.robot import statics
from tdcr_torch.robot._fused import inductor as kernels
from tdcr_torch.robot.lie import compose_chain, magnus4_simpson, se3_exp

from conftest import assert_fused_fk_matches_eager, random_q


def _strain_problem(robot, B, seed):
    q = random_q(robot, B, seed=seed)
    tau, ell, _ = robot.split_q(q)
    r, rd = routing(robot.theta_c, robot.dist_c, robot._segment_grids(ell, 21, 0)[0].sigma)
    x = statics.linear_strain_guess(tau, r, robot.kse, robot.kbt)
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)
    return tau, r, rd, x


@pytest.mark.parametrize("name", ["plane", "pleural"])
def test_fused_newton_step_equals_reference_newton_step(name, request):
    """One fused step (unrolled tendon sum + LDLᵀ) equals x − J⁻¹F from the component-wise
    residual and Jacobian with a LAPACK solve, to 1e-12 (relative to |x|)."""
    robot = request.getfixturevalue(name)
    tau, r, rd, x = _strain_problem(robot, 7, seed=1)
    F, J, _ = statics._residual_and_jacobian(x, tau, r, rd, robot.kse, robot.kbt)
    ref = x - torch.linalg.solve(J, F[..., None])[..., 0]
    xs = x.permute(2, 0, 1).contiguous()
    out, step = kernels.newton_step(xs, tau.T[..., None].contiguous(), *kernels.routing_soa(r, rd),
                                    robot.kse, robot.kbt)
    out = out.permute(1, 2, 0)
    scale = ref.abs().amax((-1, -2)).clamp_min(1.0)
    assert ((out - ref).abs().amax((-1, -2)) / scale).max() < 1e-12
    want = (ref - x).abs().amax((-1, -2)) / scale
    assert torch.allclose(step, want, rtol=1e-9, atol=1e-15)


def test_fused_pose_and_speeds_equal_reference(plane):
    q = random_q(plane, 5, seed=2)
    tau, _, _ = plane.split_q(q)
    r, rd = routing(plane.theta_c, plane.dist_c, plane._segment_grids(None, 21, 0)[0].sigma)
    x = statics.solve_strains(tau, r, rd, plane.kse, plane.kbt).x  # (B, 41, 6)
    h = torch.full((5, 1), 0.01, dtype=x.dtype)
    Rj, tj = se3_exp(*magnus4_simpson(x[:, 0:-1:2], x[:, 1::2], x[:, 2::2], h))
    R0 = torch.eye(3, dtype=x.dtype).expand(5, 3, 3)
    Rref, pref = compose_chain(R0, Rj, tj, scan_below=0)
    soa = lambda a: a.permute(2, 1, 0).contiguous()  # noqa: E731  (B, K, 6) -> (6, K, B)
    R, p = kernels.pose_chain(soa(x[:, 0:-1:2]), soa(x[:, 1::2]), soa(x[:, 2::2]), h.T, R0)
    assert (R - Rref).abs().max() < 1e-14 and (p - pref).abs().max() < 1e-15
    na, nv = kernels.tendon_speeds(x.permute(2, 0, 1), *kernels.routing_soa(r, rd))
    na_ref, _ = statics.tendon_tangents(x, r, rd)
    assert (na.permute(1, 2, 0) - na_ref[..., 0]).abs().max() < 1e-15
    assert (nv - x[..., :3].norm(dim=-1)).abs().max() < 1e-15


needs_compiler = pytest.mark.skipif(not kernels.compile_available(), reason="no C++ compiler for TorchInductor")


@needs_compiler
@pytest.mark.parametrize("robot_file,dtype,tol", [
    ("paper_plane", torch.float64, 1e-13),
    ("paper_pleural", torch.float64, 1e-13),
    ("paper_plane", torch.float32, 2e-6),
    ("rao2021_two_segment", torch.float64, 1e-13),
])
def test_compiled_fk_equals_eager_fk(robot_file, dtype, tol):
    """backend="inductor" (TorchInductor kernels for the gradient-free parts) gives the eager FK's
    results: every output field, float64 to 1e-13 (m, 1/m), float32 to 2e-6; gradients (which
    come from the eager path with this backend) agree too."""
    fast = assert_fused_fk_matches_eager(robot_file, dtype, tol, backend="inductor")
    assert fast.backend.name == "inductor"

