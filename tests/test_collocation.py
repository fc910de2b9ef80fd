"""Chebyshev collocation of the strain solve, and the log-depth pose chain."""

import numpy as np
import pytest
import torch

from tdcr_torch.robot.routing import routing
from tdcr_torch.robot.collocation import clenshaw_curtis_weights, interp_matrix, lobatto_points
from tdcr_torch.robot.lie import compose_chain, so3_exp

from conftest import random_q


def test_interpolation_and_quadrature_exact_for_polynomials():
    n = 12
    x = lobatto_points(n)
    assert x[0] == 0.0 and x[-1] == pytest.approx(1.0, abs=1e-15) and np.all(np.diff(x) > 0)
    t = np.linspace(0, 1, 37)
    p = np.polynomial.Polynomial(np.random.default_rng(0).normal(size=n))  # degree n-1
    assert np.abs(interp_matrix(n, t) @ p(x) - p(t)).max() < 1e-12
    w = clenshaw_curtis_weights(n)
    P = p.integ()
    assert w @ p(x) == pytest.approx(P(1.0) - P(0.0), abs=1e-13)
    # interpolation onto a point set including the nodes reproduces them exactly
    assert np.array_equal(interp_matrix(n, x), np.eye(n))


def test_collocated_fk_matches_grid_solve(plane):
    """paper_plane ships n_colloc = 32: within 1e-11 m (positions) and 1e-6 1/m (u) of the
    pointwise grid solve over the full tension range. Tendon lengths (Clenshaw–Curtis on the
    collocation points) are closer to a 4x finer grid's than the default grid's Simpson rule is."""
    assert plane.n_colloc == 32
    q = random_q(plane, 32, seed=3)
    a = plane.fk(q)
    b = plane.fk(q, n_colloc=0)
    assert (a.positions - b.positions).norm(dim=-1).max() < 1e-11
    assert (a.u - b.u).abs().max() < 1e-6
    fine = plane.fk(q, n_nodes=161, n_colloc=0).tendon_lengths
    err_cc = (a.tendon_lengths - fine).abs().max()
    err_simpson = (b.tendon_lengths - fine).abs().max()
    assert err_cc < 1e-10 and err_cc < err_simpson / 10, (err_cc, err_simpson)
    assert (a.backbone_length - b.backbone_length).abs().max() < 1e-9


def test_collocation_error_decreases_spectrally(plane):
    q = random_q(plane, 8, seed=4)
    ref = plane.fk(q, n_colloc=0).tip
    errs = [(plane.fk(q, n_colloc=n).tip - ref).norm(dim=-1).max().item() for n in (12, 20, 28)]
    assert errs[0] > 30 * errs[1] > 900 * errs[2], errs


def test_bad_n_colloc(plane):
    with pytest.raises(ValueError, match="n_colloc"):
        plane.fk(plane.home(), n_colloc=1)


@pytest.mark.parametrize("B", [1, 100])
def test_compose_chain_scan_equals_loop(B):
    g = torch.Generator().manual_seed(0)
    K = 13
    R = so3_exp(0.3 * torch.randn(B, K, 3, generator=g, dtype=torch.float64))
    t = torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    R0 = so3_exp(torch.randn(B, 3, generator=g, dtype=torch.float64))
    Ra, pa = compose_chain(R0, R, t, scan_below=10**9)
    Rb, pb = compose_chain(R0, R, t, scan_below=0)
    assert Ra.shape == (B, K + 1, 3, 3) and pa.shape == (B, K + 1, 3)
    assert (Ra - Rb).abs().max() < 1e-13 and (pa - pb).abs().max() < 1e-13


def test_strain_jacobian_is_the_residuals_derivative(plane, pleural):
    """The analytic Jacobian of the strain residual equals autograd's derivative of the residual."""
    from tdcr_torch.robot import statics

    for rob in (plane, pleural):
        q = random_q(rob, 3, seed=8)
        tau, ell, _ = rob.split_q(q)
        r, rd = routing(rob.theta_c, rob.dist_c, rob._segment_grids(ell, rob.spec.backbone.n_nodes, rob.n_colloc)[0].sigma)
        g = torch.Generator().manual_seed(1)
        x = statics.linear_strain_guess(tau, r, rob.kse, rob.kbt)
        x = x + 0.05 * torch.randn(x.shape, generator=g, dtype=torch.float64)
        _, J1, _ = statics._residual_and_jacobian(x, tau, r, rd, rob.kse, rob.kbt)
        xs = x[0, :4].clone()
        Ja = torch.autograd.functional.jacobian(
            lambda z: statics._residual_and_jacobian(z, tau[0], r[0, :4] if r.shape[0] > 1 else r[0, :4],
                                                     rd[0, :4] if rd.shape[0] > 1 else rd[0, :4],
                                                     rob.kse, rob.kbt, jacobian=False)[0], xs)
        Ja = torch.stack([Ja[p, :, p, :] for p in range(4)])
        assert (Ja - J1[0, :4]).abs().max() < 1e-9 * J1.abs().max()
        # FK of one configuration equals the same row in a large batch
        a = rob.fk(q[:1]).positions
        b = rob.fk(q[:1].expand(64, -1).contiguous()).positions
        assert (a - b[:1]).abs().max() < 1e-12
