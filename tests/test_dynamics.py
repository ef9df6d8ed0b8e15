import numpy as np

from tests import tolerances as tol
from lucidgames.workers import dynamics


def _generic_rk4(x, u, dt):
    def f(x):
        return np.stack([x[..., 3] * np.cos(x[..., 2]), x[..., 3] * np.sin(x[..., 2]), u[..., 0], u[..., 1]], -1)

    k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_closed_form_equals_textbook_rk4():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(50, 4)) * [10, 3, 1, 20], rng.normal(size=(50, 2))
    np.testing.assert_allclose(dynamics.step(x, u, 0.15), _generic_rk4(x, u, 0.15), atol=1e-12)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    x, u, dt, e = rng.normal(size=(20, 4)) * [10, 3, 1, 20], rng.normal(size=(20, 2)), 0.15, 1e-6
    _, A, B, _ = dynamics.step_derivatives(x, u, None, dt)
    for i in range(4):
        d = np.zeros(4); d[i] = e
        fd = (dynamics.step(x + d, u, dt) - dynamics.step(x - d, u, dt)) / (2 * e)
        np.testing.assert_allclose(A[..., :, i], fd, atol=tol.FD_JACOBIAN * 100)
    for i in range(2):
        d = np.zeros(2); d[i] = e
        fd = (dynamics.step(x, u + d, dt) - dynamics.step(x, u - d, dt)) / (2 * e)
        np.testing.assert_allclose(B[..., :, i], fd, atol=tol.FD_JACOBIAN * 100)


def test_weighted_hessian_matches_finite_differences_of_jacobian():
    rng = np.random.default_rng(2)
    x, u, lam, dt, e = rng.normal(size=(10, 4)), rng.normal(size=(10, 2)), rng.normal(size=(10, 4)), 0.15, 1e-6
    H = dynamics.step_derivatives(x, u, lam, dt)[3]

    def lam_grad(x, u):  # d/dw (lam . f) for w = (psi, v, omega, a)
        _, A, B, _ = dynamics.step_derivatives(x, u, None, dt)
        return np.einsum("ni,nij->nj", lam, np.concatenate([A[..., :, 2:4], B], -1))

    for i in range(4):
        xp, xm, up, um = x.copy(), x.copy(), u.copy(), u.copy()
        if i < 2:
            xp[:, 2 + i] += e; xm[:, 2 + i] -= e
        else:
            up[:, i - 2] += e; um[:, i - 2] -= e
        np.testing.assert_allclose(H[:, :, i], (lam_grad(xp, up) - lam_grad(xm, um)) / (2 * e), atol=1e-6)
    np.testing.assert_allclose(H, np.swapaxes(H, -1, -2), atol=1e-12)


def test_step_derivatives_state_agrees_with_step():
    """linearise takes the dynamics residual from step_derivatives, evaluate from step: two
    codings of the same RK4 step (a sum over stages and a matrix product)."""
    rng = np.random.default_rng(3)
    x, u, lam = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 7, 2)), rng.normal(size=(3, 7, 4))
    f, _, _, H = dynamics.step_derivatives(x, u, lam, 0.15)
    np.testing.assert_allclose(f, dynamics.step(x, u, 0.15), rtol=0, atol=1e-12)
    assert H is not None and dynamics.step_derivatives(x, u, None, 0.15)[3] is None
