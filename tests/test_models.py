"""Models: closed forms equal scikit-learn's, state round trips, shapes and errors."""

import numpy as np
import pytest
import torch

from tdcr_torch.models import LinearRidge, RBFKernelRidge, TrajectoryNetwork, build_model, model_kind


def _data(n=40, k=6, M=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, k, generator=g, dtype=torch.float64) * 0.1
    X[:, -1] = 1.0  # the paper's constant bias entry
    W = torch.randn(k, 3 * M, generator=g, dtype=torch.float64)
    T = (torch.sin(3 * X @ W) * 0.05).reshape(n, M, 3)
    return X, T


@pytest.mark.parametrize("alpha", [0.01, 0.1, 1.0, 10.0])
def test_ridge_equals_sklearn(alpha):
    from sklearn.linear_model import Ridge

    X, T = _data()
    m = LinearRidge(6, 9, alpha=alpha).fit(X[:30], T[:30])
    ref = Ridge(alpha=alpha, fit_intercept=False, solver="cholesky").fit(X[:30].numpy(), T[:30].reshape(30, -1).numpy())
    got = m(X[30:]).reshape(10, -1).detach().numpy()
    assert np.abs(got - ref.predict(X[30:].numpy())).max() <= 1e-8


@pytest.mark.parametrize("alpha, gamma", [(0.01, 10.0), (0.1, 1.0), (1.0, 100.0), (10.0, 0.01)])
def test_kernel_ridge_equals_sklearn(alpha, gamma):
    from sklearn.kernel_ridge import KernelRidge

    X, T = _data()
    m = RBFKernelRidge(6, 9, alpha=alpha, gamma=gamma).fit(X[:30], T[:30])
    ref = KernelRidge(kernel="rbf", alpha=alpha, gamma=gamma).fit(X[:30].numpy(), T[:30].reshape(30, -1).numpy())
    got = m(X[30:]).reshape(10, -1).detach().numpy()
    assert np.abs(got - ref.predict(X[30:].numpy())).max() <= 1e-8


def test_unpenalized_fit_with_dependent_context_columns_is_minimum_norm():
    """p_ref on a plane makes [x, y, z, 1] linearly dependent: the alpha = 0 fit is the
    minimum-norm least-squares solution (numpy's SVD lstsq), and its predictions do not depend
    on the order of the training rows."""
    g = torch.Generator().manual_seed(3)
    n, M = 30, 9
    a, b = torch.rand(n, generator=g, dtype=torch.float64), torch.rand(n, generator=g, dtype=torch.float64)
    p = torch.tensor([0.1, 0.0, 0.05], dtype=torch.float64) + a[:, None] * torch.tensor([0.03, 0.01, 0.0], dtype=torch.float64) \
        + b[:, None] * torch.tensor([0.0, 0.02, 0.04], dtype=torch.float64)
    X = torch.cat((p, torch.rand(n, 2, generator=g, dtype=torch.float64) * 0.02, torch.ones(n, 1, dtype=torch.float64)), 1)
    assert torch.linalg.matrix_rank(X) == 5  # six columns, rank five
    T = (torch.sin(20 * X[:, :5] @ torch.randn(5, 3 * M, generator=g, dtype=torch.float64))).reshape(n, M, 3) * 0.01
    m = LinearRidge(6, M, alpha=0.0).fit(X, T)
    ref = np.linalg.lstsq(X.numpy(), T.reshape(n, -1).numpy(), rcond=None)[0]
    assert np.abs(m.W.numpy() - ref).max() <= 1e-9
    perm = torch.randperm(n, generator=g)
    m2 = LinearRidge(6, M, alpha=0.0).fit(X[perm], T[perm])
    assert (m2(X) - m(X)).abs().max() <= 1e-12


def test_kernel_ridge_with_fewer_centres_is_primal_ridge_on_features():
    X, T = _data()
    m = RBFKernelRidge(6, 9, alpha=0.1, gamma=10.0, n_centers=8).fit(X, T)
    assert m.centers.shape == (8, 6)
    Phi = m.features(X)
    W = torch.linalg.solve(Phi.T @ Phi + 0.1 * torch.eye(8, dtype=torch.float64), Phi.T @ T.reshape(40, -1))
    assert torch.allclose(m(X).reshape(40, -1), Phi @ W, atol=1e-12)


@pytest.mark.parametrize("kind, hp", [("ridge", dict(alpha=0.1)), ("kernel_ridge", dict(alpha=0.01, gamma=10.0)),
                                      ("mlp", dict(depth=2, width=16))])
def test_state_round_trip_and_shapes(kind, hp):
    X, T = _data()
    m = build_model(kind, context_dim=6, n_waypoints=9, **hp)
    if m.closed_form:
        m.fit(X, T)
    y = m(X)
    assert y.shape == (40, 9, 3) and model_kind(m) == kind
    m2 = build_model(kind, **m.hparams())
    m2.load_state_dict(m.state_dict())
    # the same computation on the same values; a tolerance, as the thread schedule may change
    # a reduction's order (issue 21)
    torch.testing.assert_close(m2(X), y, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="context: expected shape"):
        m(X[:, :5])


def test_standardization_round_trip():
    X, T = _data()
    a = LinearRidge(6, 9, alpha=1e-6, standardize=True).fit(X, T)
    assert a.ctx_std[-1] == 1 and a.ctx_mean[-1] == 0  # the constant bias is left alone
    b = LinearRidge(6, 9, alpha=1e-6).fit(X, T)
    # with (almost) no penalty, standardizing an affine model does not change its predictions
    assert (a(X) - b(X)).abs().max() < 1e-6


def test_mlp_learns_a_smooth_map():
    X, T = _data(n=64)
    torch.manual_seed(0)
    m = TrajectoryNetwork(6, 9, depth=2, width=64, standardize=True).double()
    m.set_scaling(X, T)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    base = ((T - T.mean(0)) ** 2).mean().item()
    for _ in range(600):
        opt.zero_grad()
        loss = ((m(X) - T) ** 2).mean()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * base
