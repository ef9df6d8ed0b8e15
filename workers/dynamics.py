"""Unicycle dynamics discretised with RK4 under zero-order-hold controls.

State x = (px [m], py [m], heading psi [rad], speed v [m/s]); control u = (yaw rate omega
[rad/s], acceleration a [m/s^2]). Heading and speed evolve linearly within a step, so the
four RK4 stages sample them exactly at s = 0, dt/2, dt/2, dt and RK4 reduces to Simpson's
rule on the velocity: px' = px + dt/6 * sum_j c_j (v + a s_j) cos(psi + omega s_j) with
c = (1, 4, 1), s = (0, dt/2, dt). That closed form gives exact Jacobians and Hessians.

Arrays broadcast over any leading axes: x (..., 4), u (..., 2).
"""

from __future__ import annotations

from functools import lru_cache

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


@lru_cache(maxsize=16)
def _moments(dt: float):
    """Stage times s (3,), [1, s] (3, 2), [w, w s] (3, 2) and [1, s, s^2] (3, 3), w the
    Simpson weights."""
    s = np.array([0.0, 0.5 * dt, dt])
    w = (dt / 6.0) * _C
    return s, np.stack([np.ones(3), s], 1), np.stack([w, w * s], 1), np.stack([np.ones(3), s, s * s], 1)


def step_derivatives(x: np.ndarray, u: np.ndarray, lam: np.ndarray | None, dt: float):
    """`step`, its Jacobians A (..., 4, 4), B (..., 4, 2) and, with lam (..., 4), the
    weighted Hessian sum_i lam_i d^2 f_i / dw^2 over w = (psi, v, omega, a) (else None), from one set of stage values:
    every entry is a sum over the three Simpson stages, taken as one matrix product."""
    _, S1, W1, S2 = _moments(float(dt))
    _, _, g, w, c, sn = _stages(x, u, dt)
    gc, gs = (g * c) @ S1, (g * sn) @ S1  # (..., 2): sum_k g c, sum_k g c s
    wc, ws = c @ W1, sn @ W1  # sum_k w c, sum_k w c s
    lead = x.shape[:-1]
    f = np.empty(lead + (4,))
    f[..., 0] = x[..., 0] + gc[..., 0]
    f[..., 1] = x[..., 1] + gs[..., 0]
    f[..., 2] = x[..., 2] + dt * u[..., 0]
    f[..., 3] = x[..., 3] + dt * u[..., 1]
    A = np.zeros(lead + (4, 4))
    A[..., [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    A[..., 0, 2] = -gs[..., 0]
    A[..., 1, 2] = gc[..., 0]
    A[..., 0, 3] = wc[..., 0]
    A[..., 1, 3] = ws[..., 0]
    B = np.zeros(lead + (4, 2))
    B[..., 0, 0] = -gs[..., 1]
    B[..., 1, 0] = gc[..., 1]
    B[..., 0, 1] = wc[..., 1]
    B[..., 1, 1] = ws[..., 1]
    B[..., 2, 0] = dt
    B[..., 3, 1] = dt
    if lam is None:
        return f, A, B, None
    lx, ly = lam[..., 0:1], lam[..., 1:2]
    # d2/dwi dwj [g F(th)], F = lx cos + ly sin, th = psi + om s, g = w (v + a s):
    # g F'' dth_i dth_j + w F' (dg_i dth_j + dg_j dth_i), dth = (1, 0, s, 0), dg = (0, 1, 0, s)
    m2 = (-g * (lx * c + ly * sn)) @ S2  # sum_k g F'' * (1, s, s^2)
    m1 = ((-lx * sn + ly * c) * w) @ S2  # sum_k w F' * (1, s, s^2)
    H = np.zeros(lead + (4, 4))
    H[..., 0, 0] = m2[..., 0]
    H[..., 0, 2] = H[..., 2, 0] = m2[..., 1]
    H[..., 2, 2] = m2[..., 2]
    H[..., 0, 1] = H[..., 1, 0] = m1[..., 0]
    H[..., 0, 3] = H[..., 3, 0] = m1[..., 1]
    H[..., 1, 2] = H[..., 2, 1] = m1[..., 1]
    H[..., 2, 3] = H[..., 3, 2] = m1[..., 2]
    return f, A, B, H


def rollout(x0: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
    """States from controls. x0 (M, 4), U (M, N-1, 2) -> X (M, N, 4) with X[:, 0] = x0."""
    M, K, _ = U.shape
    X = np.empty((M, K + 1, 4))
    X[:, 0] = x0
    for k in range(K):
        X[:, k + 1] = step(X[:, k], U[:, k], dt)
    return X


def shift_plan(X: np.ndarray, U: np.ndarray, dt: float, knots: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A plan shifted `knots` knots forward for a warm start: each time the last control
    repeated and the last state propagated with it. X (..., N, 4), U (..., N-1, 2)."""
    for _ in range(knots):
        X = np.concatenate([X[..., 1:, :], step(X[..., -1, :], U[..., -1, :], dt)[..., None, :]], -2)
        U = np.concatenate([U[..., 1:, :], U[..., -1:, :]], -2)
    return X, U
