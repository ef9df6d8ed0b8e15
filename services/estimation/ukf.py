"""Unscented Kalman filter from pure parts: scaled sigma points and the measurement update.

Shapes: mean (q,), cov (q, q), sigma points Theta (2q+1, q), predicted measurements
chi (2q+1, m), measurement z (m,). The measurement function is not called here: the caller
evaluates it on the sigma points (locally in tests, on the worker pool in the service).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class UKFOptions:
    """Scaled sigma points (Wan & van der Merwe): lambda = alpha^2 (q + kappa) - q."""

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.alpha) and self.alpha > 0 and np.isfinite(self.beta) and np.isfinite(self.kappa)):
            raise ValueError("UKFOptions: alpha must be > 0; alpha, beta, kappa finite")


@dataclass(frozen=True)
class SigmaPoints:
    points: np.ndarray  # (2q+1, q)
    wm: np.ndarray  # (2q+1,) mean weights
    wc: np.ndarray  # (2q+1,) covariance weights


def nearest_spd(cov: np.ndarray, floor: float = 1e-10) -> np.ndarray:
    """Symmetric, with eigenvalues at least `floor`."""
    c = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(c)
    if w.min() >= floor:
        return c
    return (V * np.maximum(w, floor)) @ V.T


def sigma_points(mean: np.ndarray, cov: np.ndarray, opts: UKFOptions,
                 alphas: np.ndarray | None = None) -> SigmaPoints:
    """The scaled sigma points mean +- c_i L_i, L_i the i-th column of cov's Cholesky factor and
    c_i = alpha_i sqrt(q + kappa), each pair weighted 1 / (2 c_i^2), the central point the rest.
    alphas (q,): a spread per direction (default: opts.alpha for all, Wan & van der Merwe's
    points); the weighted mean and covariance are mean and cov whatever the spreads."""
    q = mean.size
    a = np.full(q, opts.alpha) if alphas is None else np.asarray(alphas, float)
    if a.shape != (q,) or not np.all(np.isfinite(a) & (a > 0)):
        raise ValueError(f"sigma_points: alphas must be {q} finite spreads > 0")
    if q + opts.kappa <= 0:
        raise ValueError("UKFOptions: q + kappa must be positive")
    c2 = a**2 * (q + opts.kappa)  # (q,) each direction's q + lambda
    L = np.linalg.cholesky(nearest_spd(cov)) * np.sqrt(c2)[None, :]
    pts = np.vstack([mean, mean + L.T, mean - L.T])  # columns of L are the square-root directions
    wm = np.concatenate([[1.0 - np.sum(1.0 / c2)], np.tile(0.5 / c2, 2)])
    wc = wm.copy()
    wc[0] += 1 - np.mean(a**2) + opts.beta
    return SigmaPoints(pts, wm, wc)


# [-] a direction's points come no nearer the mean than this share of their usual distance: a
# mean on a bound of the box is left to the projection, not to weights that grow without end
BOX_SHARE_MIN = 0.25


def sigma_points_in_box(mean: np.ndarray, cov: np.ndarray, opts: UKFOptions, lo: np.ndarray,
                        hi: np.ndarray, alphas: np.ndarray | None = None) -> SigmaPoints:
    """`sigma_points` with each symmetric pair +-t_i L_i brought in to the box [lo, hi] (q,): t_i
    is the largest share in [BOX_SHARE_MIN, 1] of the usual distance that keeps both points
    inside (1 where they already are). The pair's weights grow by 1 / t_i^2 and the central point
    takes the rest, so the weighted mean and covariance are still exactly mean and cov."""
    sp = sigma_points(mean, cov, opts, alphas)
    q = mean.size
    L = sp.points[1:q + 1] - mean  # row i: the i-th direction
    room = np.maximum(np.minimum(hi - mean, mean - lo), 0.0)  # (q,) to the nearer bound
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(np.abs(L) > 0, room[None, :] / np.abs(L), np.inf)
    t = np.clip(np.min(share, axis=1), BOX_SHARE_MIN, 1.0)  # (q,)
    if np.all(t == 1.0):
        return sp
    D = t[:, None] * L
    w = np.tile(sp.wm[1:q + 1] / t**2, 2)
    centre = 1.0 - w.sum()
    return SigmaPoints(np.vstack([mean, mean + D, mean - D]), np.concatenate([[centre], w]),
                       np.concatenate([[centre + sp.wc[0] - sp.wm[0]], w]))


Residual = Callable[[np.ndarray, np.ndarray], np.ndarray]


def plain_residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a - b


def angle_residual(angle_index: np.ndarray) -> Residual:
    """Residual that wraps the components at `angle_index` to [-pi, pi)."""

    def res(a, b):
        d = a - b
        d[..., angle_index] = (d[..., angle_index] + np.pi) % (2 * np.pi) - np.pi
        return d

    return res


def weighted_mean(chi: np.ndarray, wm: np.ndarray, residual: Residual) -> np.ndarray:
    """Weighted mean that respects the residual: the naive mean, corrected by the mean residual."""
    ref = chi[0]
    return ref + wm @ residual(chi, ref[None, :])


@dataclass(frozen=True)
class UKFUpdate:
    mean: np.ndarray
    cov: np.ndarray
    predicted: np.ndarray  # (m,) predicted measurement
    innovation_cov: np.ndarray  # (m, m)
    gain: np.ndarray  # (q, m)


def measurement_update(sp: SigmaPoints, chi: np.ndarray, z: np.ndarray, R: np.ndarray,
                       residual: Residual = plain_residual) -> UKFUpdate:
    """Update the belief whose sigma points are `sp` with measurement z."""
    mu = sp.wm @ sp.points
    zbar = weighted_mean(chi, sp.wm, residual)
    dz = residual(chi, zbar[None, :])
    dth = sp.points - mu
    P = (sp.wc[:, None] * dz).T @ dz + R
    S = (sp.wc[:, None] * dth).T @ dz
    K = np.linalg.solve(P.T, S.T).T
    mean = mu + K @ residual(z[None, :], zbar[None, :])[0]
    cov_pts = (sp.wc[:, None] * dth).T @ dth
    cov = nearest_spd(cov_pts - K @ P @ K.T)
    return UKFUpdate(mean, cov, zbar, P, K)


def linearized_update(mean: np.ndarray, cov: np.ndarray, sp: SigmaPoints, chi: np.ndarray, z: np.ndarray,
                      R: np.ndarray, residual: Residual = plain_residual) -> UKFUpdate:
    """Update the prior (mean (q,), cov (q, q)) with measurement z through the statistical linear
    regression of the measurement function over the sigma points `sp` of another density, chi
    their predictions: z = A theta + b + e, e ~ N(0, Omega + R), Omega the regression's residual
    covariance (iterated posterior linearisation, Garcia-Fernandez et al. 2015). With `sp` drawn
    from the prior itself this is `measurement_update`."""
    mu = sp.wm @ sp.points
    zbar = weighted_mean(chi, sp.wm, residual)
    dz = residual(chi, zbar[None, :])
    dth = sp.points - mu
    P_pts = (sp.wc[:, None] * dth).T @ dth
    A = np.linalg.solve(P_pts, (sp.wc[:, None] * dth).T @ dz).T  # (m, q)
    # not clipped: with a negative central weight the regression's residual covariance can be
    # indefinite, and unclipped it makes the first iteration the unscented update exactly
    omega = (sp.wc[:, None] * dz).T @ dz - A @ P_pts @ A.T
    S = A @ cov @ A.T + omega + R
    K = np.linalg.solve(S, A @ cov).T
    predicted = zbar + A @ (mean - mu)
    new_mean = mean + K @ residual(z[None, :], predicted[None, :])[0]
    return UKFUpdate(new_mean, nearest_spd(cov - K @ S @ K.T), predicted, S, K)


def moments(sp: SigmaPoints) -> tuple[np.ndarray, np.ndarray]:
    """The sigma points' weighted mean (q,) and covariance (q, q), made positive definite."""
    mu = sp.wm @ sp.points
    d = sp.points - mu
    return mu, nearest_spd((sp.wc[:, None] * d).T @ d)


def beyond_reach(sp: SigmaPoints, mean: np.ndarray) -> bool:
    """Whether `mean` (q,) lies further from the sigma points' mean, in the metric of their
    covariance, than the nearest of the points: the regression over them was extrapolated."""
    mu, cov = moments(sp)
    inv = np.linalg.inv(cov)
    reach = min(float(p @ inv @ p) for p in sp.points[1:] - mu)
    return float((mean - mu) @ inv @ (mean - mu)) > reach * (1.0 + 1e-9)
