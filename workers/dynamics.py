"""Unicycle dynamics discretised with RK4 under zero-order-hold controls.

State x = (px [m], py [m], heading psi [rad], speed v [m/s]); control u = (yaw rate omega
[rad/s], acceleration a [m/s^2]). Heading and speed evolve linearly within a step, so the
four RK4 stages sample them exactly at s = 0, dt/2, dt/2, dt and RK4 reduces to Simpson's
rule on the velocity: px' = px + dt/6 * sum_j c_j (v + a s_j) cos(psi + omega s_j) with
c = (1, 4, 1), s = (0, dt/2, dt). That closed form gives exact Jacobians and Hessians.

Arrays broadcast over any leading axes: x (..., 4), u (..., 2).
"""

from __future__ import annotations

import numpy as np

_C = np.array([1.0, 4.0, 1.0])


def _stages(x: np.ndarray, u: np.ndarray, dt: float):
    s = np.array([0.0, 0.5 * dt, dt])
    psi, v = x[..., 2:3], x[..., 3:4]
    om, a = u[..., 0:1], u[..., 1:2]
    th = psi + om * s  # (..., 3)
    g = (dt / 6.0) * _C * (v + a * s)  # weighted speed at each stage
    w = (dt / 6.0) * _C  # weight of d/dv
    return s, th, g, w, np.cos(th), np.sin(th)


def step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One RK4 step. x (..., 4), u (..., 2), dt [s] -> (..., 4)."""
    _, _, g, _, c, sn = _stages(x, u, dt)
    out = np.empty(np.broadcast_shapes(x.shape, x.shape[:-1] + (4,)))
    out[..., 0] = x[..., 0] + np.sum(g * c, axis=-1)
    out[..., 1] = x[..., 1] + np.sum(g * sn, axis=-1)
    out[..., 2] = x[..., 2] + dt * u[..., 0]
    out[..., 3] = x[..., 3] + dt * u[..., 1]
    return out


def step_jacobians(x: np.ndarray, u: np.ndarray, dt: float):
    """Jacobians of `step`: A = df/dx (..., 4, 4), B = df/du (..., 4, 2)."""
    s, _, g, w, c, sn = _stages(x, u, dt)
    lead = x.shape[:-1]
    A = np.zeros(lead + (4, 4))
    A[..., 0, 0] = 1.0
    A[..., 1, 1] = 1.0
    A[..., 2, 2] = 1.0
    A[..., 3, 3] = 1.0
    A[..., 0, 2] = -np.sum(g * sn, axis=-1)
    A[..., 1, 2] = np.sum(g * c, axis=-1)
    A[..., 0, 3] = np.sum(w * c, axis=-1)
    A[..., 1, 3] = np.sum(w * sn, axis=-1)
    B = np.zeros(lead + (4, 2))
    B[..., 0, 0] = -np.sum(g * s * sn, axis=-1)
    B[..., 1, 0] = np.sum(g * s * c, axis=-1)
    B[..., 0, 1] = np.sum(w * s * c, axis=-1)
    B[..., 1, 1] = np.sum(w * s * sn, axis=-1)
    B[..., 2, 0] = dt
    B[..., 3, 1] = dt
    return A, B


def step_hessian_weighted(x: np.ndarray, u: np.ndarray, lam: np.ndarray, dt: float) -> np.ndarray:
    """sum_i lam_i * d^2 f_i / dw^2 for w = (psi, v, omega, a): (..., 4, 4).

    lam (..., 4); only the position rows of f are nonlinear, so lam[..., 2:] is unused.
    """
    s, _, g, w, c, sn = _stages(x, u, dt)
    lx, ly = lam[..., 0:1], lam[..., 1:2]
    # second derivatives of g*cos(th) (x row) and g*sin(th) (y row); th = psi + om*s,
    # g = w*(v + a*s): d/dpsi th = 1, d/dom th = s, d/dv g = w, d/da g = w*s.
    cc = lx * c + ly * sn  # combination of cos-like terms
    ss = -lx * sn + ly * c  # derivative of the combination w.r.t. th
    dth = np.stack([np.ones_like(s), np.zeros_like(s), s, np.zeros_like(s)])  # (4, 3)
    dg = np.stack([np.zeros_like(s), np.ones_like(s), np.zeros_like(s), s])  # (4, 3) times w
    # d2/dwi dwj [g * F(th)] = g F'' dthi dthj + w (dgi dthj + dgj dthi) F'
    gF2 = -g * cc  # g * F''(th)
    wF1 = w * ss  # w * F'(th)
    H = np.einsum("...k,ik,jk->...ij", gF2, dth, dth)
    cross = np.einsum("...k,ik,jk->...ij", wF1, dg, dth)
    return H + cross + np.swapaxes(cross, -1, -2)


def rollout(x0: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
    """States from controls. x0 (M, 4), U (M, N-1, 2) -> X (M, N, 4) with X[:, 0] = x0."""
    M, K, _ = U.shape
    X = np.empty((M, K + 1, 4))
    X[:, 0] = x0
    for k in range(K):
        X[:, k + 1] = step(X[:, k], U[:, k], dt)
    return X


def shift_plan(X: np.ndarray, U: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A plan shifted one knot forward for a warm start: the last control repeated and the
    last state propagated with it. X (..., N, 4), U (..., N-1, 2)."""
    Xs = np.concatenate([X[..., 1:, :], step(X[..., -1, :], U[..., -1, :], dt)[..., None, :]], -2)
    Us = np.concatenate([U[..., 1:, :], U[..., -1:, :]], -2)
    return Xs, Us
