"""The robot's planners: the game at the belief mean, optionally with safety ellipses fitted
to the sigma-point predictions (the paper's robust planner), and a constant-velocity
baseline that plans around straight-line predictions of the agents."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lucidgames.workers import dynamics
from lucidgames.protocol.game import GameProblem, GameSpec, KeepOut
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.solver import solve_game

CHI2_2_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom
MIN_STD = 0.05  # [m] floor on an ellipse's spread, so that agreeing sigma points still make a disk
# the most heading [rad] and speed [m/s] uncertainty an ellipse carries over the horizon: a
# vehicle just seen by position has no measured velocity at all, and a car on a road keeps
# within these of what its track says
SPREAD_HEADING_STD = 0.1
SPREAD_SPEED_STD = 2.0


@dataclass(frozen=True)
class Ellipses:
    """Per agent a and knot k = 1..N-1: centre (A, N-1, 2) [m], semi-axes (A, N-1, 2) [m]
    along the columns of `axes` (A, N-1, 2, 2), and E = the keep-out shape matrix."""

    centers: np.ndarray
    semi_axes: np.ndarray
    axes: np.ndarray
    shapes: np.ndarray


def fit_ellipses(positions: np.ndarray, wm: np.ndarray, wc: np.ndarray, inflate: np.ndarray,
                 extra: np.ndarray | None = None) -> Ellipses:
    """positions (S, A, K, 2) of S sigma points; inflate (A,) [m] the radii to add; extra
    (A, K, 2, 2) [m^2] a covariance added to the sample's (the agents' state uncertainty).

    The ellipse is the 95 % confidence ellipse of the weighted sample (and `extra`), enlarged if
    needed so that it contains every sigma point, then its semi-axes grown by `inflate`, which
    contains the Minkowski sum of the ellipse and a disk of that radius."""
    c = np.einsum("s,sakd->akd", wm, positions)
    d = positions - c[None]
    S = np.einsum("s,sakd,sake->akde", wc, d, d)
    if extra is not None:
        S = S + extra
    w, V = np.linalg.eigh(0.5 * (S + np.swapaxes(S, -1, -2)))
    w = np.maximum(w, MIN_STD**2)
    # Mahalanobis distance of every sigma point; the scale covers the farthest and the 95 % level
    proj = np.einsum("akde,sakd->sake", V, d)
    m2 = np.max(np.sum(proj**2 / w[None], -1), axis=0)
    scale = np.maximum(CHI2_2_95, m2 * (1 + 1e-9))
    semi = np.sqrt(scale[..., None] * w) + inflate[:, None, None]
    E = np.einsum("akdi,aki,akei->akde", V, 1.0 / semi**2, V)
    return Ellipses(c, semi, V, E)


def shift_trajectories(X: np.ndarray) -> np.ndarray:
    """Trajectories from x_{t-1} (..., N, 4) re-indexed to start at x_t: drop the first knot,
    extrapolate the last one by its final increment."""
    out = np.concatenate([X[..., 1:, :], X[..., -1:, :] + (X[..., -1:, :] - X[..., -2:-1, :])], axis=-2)
    return out


BRAKE_DECEL = 3.0  # [m/s^2] the fallback manoeuvre the safety ellipses must always leave open
SHRINK_MARGIN = 1e-3


def braking_stays_on_road(spec: GameSpec, X: np.ndarray, decel: float = BRAKE_DECEL,
                          tol: float = 0.05, spacing: float = 0.5) -> bool:
    """Whether, from every knot of the robot's plan X (N, 4), braking to a stop at `decel`
    [m/s^2] along the road (+x), holding the lateral position as a driver braking in its lane
    does, keeps the robot's disk on the road (within tol [m]; checked every `spacing` [m])."""
    r = spec.road_radii()[0]
    reach = np.maximum(X[:, 3], 0.0) ** 2 / (2.0 * decel)  # stopping distance [m] (N,)
    s = np.minimum(np.arange(0.0, float(reach.max()) + spacing, spacing)[None], reach[:, None])
    low, _ = spec.road.lower(X[:, 0, None] + s)
    y = X[:, 1, None]
    return bool(np.all(y - r >= low - tol) and np.all(y + r <= spec.road.y_max + tol))


def escape_start(X_escape: np.ndarray, U_escape: np.ndarray, guess) -> tuple[np.ndarray, np.ndarray]:
    """A warm start (X (M, N, 4), U (M, N-1, 2)): the robot (player 0) on its escape manoeuvre
    (states X_escape (N, 4), controls U_escape (N-1, 2)), the agents as in guess (any object
    with X and U)."""
    X, U = np.array(guess.X, float), np.array(guess.U, float)
    X[0], U[0] = X_escape, U_escape
    return X, U


def shrink_to_admit(ell: Ellipses, ref: np.ndarray) -> Ellipses:
    """Shrink (scale E up) every ellipse that contains the reference position of its knot,
    ref (N-1, 2), until the reference lies just outside, so that braking stays feasible."""
    d = ref[None] - ell.centers
    m = np.einsum("akd,akde,ake->ak", d, ell.shapes, d)
    scale = np.where(m < 1.0, (1.0 + SHRINK_MARGIN) / np.maximum(m, 1e-12), 1.0)
    return Ellipses(ell.centers, ell.semi_axes / np.sqrt(scale)[..., None], ell.axes, ell.shapes * scale[..., None, None])


def state_spread(x: np.ndarray, x_var: np.ndarray, n_knots: int, dt: float) -> np.ndarray:
    """(A, N-1, 2, 2) [m^2] the position covariance at knots 1..N-1 of agents whose state x
    (A, 4) is known to within the variances x_var (A, 4) (x, y, heading, speed; independent),
    carried at constant velocity: Var p(t) = diag(var x, var y) + (v t)^2 var(heading) n n^T +
    t^2 var(speed) d d^T, d the heading's direction and n its normal."""
    t = dt * np.arange(1, n_knots)  # (K,)
    th, v = x[:, 2], np.maximum(x[:, 3], 0.0)
    d = np.stack([np.cos(th), np.sin(th)], -1)  # (A, 2)
    n = np.stack([-np.sin(th), np.cos(th)], -1)
    out = np.zeros((x.shape[0], len(t), 2, 2))
    out[..., 0, 0] += x_var[:, 0, None]
    out[..., 1, 1] += x_var[:, 1, None]
    out += ((v[:, None] * t[None]) ** 2 * x_var[:, 2, None])[..., None, None] * np.einsum("ad,ae->ade", n, n)[:, None]
    out += (t[None] ** 2 * x_var[:, 3, None])[..., None, None] * np.einsum("ad,ae->ade", d, d)[:, None]
    return out


def robust_keep_out(spec: GameSpec, sigma_X: np.ndarray, wm: np.ndarray, wc: np.ndarray,
                    escape: np.ndarray | None = None, x_var: np.ndarray | None = None) -> tuple[KeepOut, Ellipses]:
    """Safety ellipses for the robot (player 0) from sigma trajectories (S, M, N, 4) that
    already start at the current state. With escape (N-1, 2), the robot's positions at knots
    1..N-1 of a manoeuvre that must stay open (braking in its lane), ellipses that would forbid
    it are shrunk to let it: under large uncertainty the robot then slows down behind the
    keep-out zone instead of finding no plan. With x_var (M, 4), the players'
    state variances (a vehicle seen by position alone), each ellipse also holds the spread
    that state uncertainty gives its positions (`state_spread`)."""
    pos = sigma_X[:, 1:, 1:, :2]  # agents, knots 1..N-1
    r = np.asarray(spec.radii)
    extra = None
    if x_var is not None:
        v = np.array(x_var, float)[1:]
        v[:, 2] = np.minimum(v[:, 2], SPREAD_HEADING_STD ** 2)
        v[:, 3] = np.minimum(v[:, 3], SPREAD_SPEED_STD ** 2)
        extra = state_spread(sigma_X[0, 1:, 0], v, spec.n_knots, spec.dt)
    ell = fit_ellipses(pos, wm, wc, r[1:] + r[0], extra)
    if escape is not None:
        ell = shrink_to_admit(ell, escape)
    return KeepOut(0, ell.centers, ell.shapes), ell


def constant_velocity_predictions(x: np.ndarray, n_knots: int, dt: float) -> np.ndarray:
    """Straight constant-speed lines: x (A, 4) -> X (A, N, 4)."""
    U = np.zeros((x.shape[0], n_knots - 1, 2))
    return dynamics.rollout(x, U, dt)


def fading_acceleration_predictions(x: np.ndarray, accel: np.ndarray, n_knots: int, dt: float,
                                    fade_s: float, speed_max: float, lateral_fade_s: float = np.inf) -> np.ndarray:
    """Lines from each heading whose speed changes by an acceleration that fades: a(t) = accel
    exp(-t / fade_s), the speed v kept within [0, speed_max] [m/s]; the velocity across the road
    (y), v sin(psi), fades too, with the time constant lateral_fade_s [s] (inf: straight lines
    along each heading). x (A, 4), accel (A,) [m/s^2], fade_s [s] -> X (A, N, 4); positions by
    the trapezoid rule on the knots' velocities."""
    t = dt * np.arange(n_knots)
    v = x[:, 3:4] + accel[:, None] * fade_s * (1.0 - np.exp(-t / fade_s))[None]
    v = np.clip(v, 0.0, speed_max)  # (A, N)
    psi = x[:, 2:3]
    across = np.sin(psi) * np.exp(-t / lateral_fade_s)[None]  # (A, N) per unit speed
    vx, vy = v * np.cos(psi), v * across

    def path(u):
        return np.concatenate([np.zeros((x.shape[0], 1)), np.cumsum(0.5 * dt * (u[:, 1:] + u[:, :-1]), 1)], 1)

    X = np.empty((x.shape[0], n_knots, 4))
    X[..., 0] = x[:, 0:1] + path(vx)
    X[..., 1] = x[:, 1:2] + path(vy)
    # the velocity's direction, as the angle it has turned from psi (so on psi's branch)
    X[..., 2] = psi + np.arctan2(np.cos(psi) * (across - np.sin(psi)), np.cos(psi) ** 2 + np.sin(psi) * across)
    X[..., 3] = np.hypot(vx, vy)
    return X


def plan_constant_velocity(spec: GameSpec, x: np.ndarray, robot_theta: np.ndarray,
                           warm: tuple[np.ndarray, np.ndarray] | None, options: SolverOptions):
    """The robot alone, keeping out of disks around the agents' straight-line predictions.
    Returns (solution of the one-player problem, predicted agents' X (A, N, 4))."""
    pred = constant_velocity_predictions(x[1:], spec.n_knots, spec.dt)
    r = np.asarray(spec.radii)
    A, K = pred.shape[0], spec.n_knots - 1
    E = np.zeros((A, K, 2, 2))
    E[..., 0, 0] = E[..., 1, 1] = 1.0 / (r[1:] + r[0])[:, None] ** 2
    # the spec with the robot alone: every other field carries over as it is
    solo = replace(spec, radii=spec.radii[:1], lane_weights=spec.lane_weights[:1], road_margins=spec.road_margins[:1])
    pb = GameProblem(solo, x[:1], robot_theta[None], KeepOut(0, pred[:, 1:, :2], E))
    return solve_game(pb, warm, options), pred
