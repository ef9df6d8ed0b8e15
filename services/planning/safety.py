"""What the coordinator checks of a plan before it steers the robot, and the minimal-risk
manoeuvre it takes when no checked plan is fresh enough.

A plan is checked whoever solved it: every vehicle's trajectory in it must be the rollout of its
controls from the measured state, the controls and speeds within the bounds, the robot's disk on
the road and clear of every other vehicle's predicted disk, those left out of the game (at
constant velocity) too. Only a solved answer is a plan: one
that did not converge is never checked, let alone followed.

The minimal-risk manoeuvre brakes in the lane: heading back along the road toward the centre of
the lane it is in (back onto the road if it is off it, over to the next lane up if its own
closes before the robot could stop), braking at `BRAKE_DECEL`, or as hard as the bounds allow
when a vehicle ahead in the lane or the lane's end is nearer than the stopping distance. With the
way ahead clear, it does not brake in front of a vehicle close behind in its lane that would come
within the radii over the horizon if it did: it takes that vehicle's speed instead (braking no
lower, or accelerating up to it within the bounds) until a checked plan comes back. Its
heading follows a braking curve toward that centre: at most the heading from which a turn at
`TURN_SHARE` of the yaw-rate bound straightens the car exactly at the centre, so a car that
comes in steeper is turned at the bound and still stops turning short of the edge where the
bound allows it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.workers import dynamics

from .planner import BRAKE_DECEL, constant_velocity_predictions

DYNAMICS_TOL_M = 0.05  # [m] a plan's positions against the rollout of its controls from the measured state
START_TOL = 1e-6  # [m, rad, m/s] its first state against the measured one
BOUND_TOL = 1e-6  # on the controls' and speeds' bounds
ROAD_TOL_M = 0.05  # [m] the robot's disk past a road edge
HEADING_MAX = 0.2  # [rad] the steepest heading back toward the lane's centre
TURN_SHARE = 0.5  # of the yaw-rate bound: the braking curve's turn, the rest for catching up
# [-] yaw rate per radian off the curve, per 1/dt: below 1 when held over a knot (no ringing)
HEADING_GAIN_DT = 0.5


# [m] added to the robot's radius in the games it plans by on a sensor's clock: it applies each
# control a latency late and holds it over its own period, so it runs a little beside its plan
EXECUTION_MARGIN_M = 0.5
# [m] kept from the road's edges by the robot's lock-step plans: state noise moves it centimetres
# a knot, and a plan riding an edge exactly has none left after one (the road's alone: docs/design.md)
LOCKSTEP_MARGIN_M = 0.2
# [-] of the yaw-rate bound those games may use: the rest is the tracking law's, to turn the
# robot back onto a plan it has drifted from
YAW_RESERVE = 0.7


def execution_spec(spec: GameSpec) -> GameSpec:
    """The spec of the games the robot plans by on a sensor's clock: its radius grown by
    EXECUTION_MARGIN_M, the yaw-rate bound cut to YAW_RESERVE of its own. The check and the
    estimator's games keep the spec as it is."""
    return replace(spec, radii=(spec.radii[0] + EXECUTION_MARGIN_M, *spec.radii[1:]),
                   bounds=replace(spec.bounds, yaw_rate_max=YAW_RESERVE * spec.bounds.yaw_rate_max))


def lockstep_spec(spec: GameSpec) -> GameSpec:
    """The spec of the games the robot plans by in lock-step: the robot keeps LOCKSTEP_MARGIN_M
    from the road's edges."""
    return replace(spec, road_margins=(LOCKSTEP_MARGIN_M,) + (0.0,) * (spec.n_players - 1))


@dataclass(frozen=True)
class TimedPlan:
    """A checked plan and when it starts: the robot's states X (N, 4) and controls U (N-1, 2)
    from the observation at t0 [s], each control held over its knot of dt [s]."""

    t0: float
    X: np.ndarray
    U: np.ndarray
    dt: float

    def control_over(self, t: float, hold: float) -> np.ndarray | None:
        """The control (2,) that, held from t over `hold` [s] (until the next observation), follows
        the plan best: the time-weighted mean of its controls over [t, t + hold] (the plan's own
        control when that is one knot, as when observations come every knot); None past its
        horizon."""
        a = (t - self.t0) / self.dt
        k = int(np.floor(a + 1e-9))
        if k < 0 or k >= len(self.U):
            return None
        b = min(a + max(hold, 0.0) / self.dt, float(len(self.U)))
        if b <= k + 1 + 1e-9:
            return self.U[k].copy()
        edges = np.clip(np.arange(k, int(np.ceil(b - 1e-9)) + 1, dtype=float), a, b)
        w = np.diff(edges)
        return (w[:, None] * self.U[k:k + len(w)]).sum(0) / w.sum()


def tracking_control(spec: GameSpec, p: TimedPlan, t: float, hold: float, s: np.ndarray) -> np.ndarray | None:
    """The control (2,) that follows the checked plan p from the robot's state s (4,) at time t
    [s] for `hold` [s]: its own (`control_over`), the yaw rate corrected toward the plan's
    heading and lateral position at t where the robot has drifted off it (the minimal-risk
    manoeuvre's gains); None past its horizon. A plan read for several observations without
    that correction drifts with every latency."""
    u = p.control_over(t, hold)
    if u is None:
        return None
    a = float(np.clip((t - p.t0) / p.dt, 0.0, len(p.X) - 1.0))
    k = min(int(a), len(p.X) - 2)
    ref = p.X[k] + (a - k) * (p.X[k + 1] - p.X[k])
    b = spec.bounds
    gain, vm = HEADING_GAIN_DT / spec.dt, max(float(s[3]), 1.0)
    heading = ref[2] + np.clip(gain / (4.0 * vm) * (ref[1] - s[1]), -HEADING_MAX, HEADING_MAX)
    err = np.arctan2(np.sin(heading - s[2]), np.cos(heading - s[2]))
    return np.array([float(np.clip(u[0] + gain * err, -b.yaw_rate_max, b.yaw_rate_max)), u[1]])


# [s] how long after its observation a checked plan may still steer, read at the time of each
# later observation, when no newer one passes the check; past it the minimal-risk manoeuvre
PLAN_FRESH_S = 0.6


def read_on(spec: GameSpec, p: TimedPlan | None, t: float, hold: float, x: np.ndarray):
    """(control (2,) or None, whether the plan is past its freshness and finishing a manoeuvre,
    the minimal-risk manoeuvre (u, X) if it was needed to decide) for following the checked plan
    p from the joint state x (M, 4) at time t [s] over `hold` [s]: tracked while fresh, and past
    that while braking from x would leave the road (a swerve is finished); None past its horizon
    or when braking is safe."""
    u = None if p is None else tracking_control(spec, p, t, hold, x[0])
    if u is None or t - p.t0 <= PLAN_FRESH_S + 1e-9:
        return u, False, None
    braking = minimal_risk(spec, x)
    return (u if leaves_road(spec, braking[1]) else None), True, braking


def check_plan(spec: GameSpec, x: np.ndarray, X: np.ndarray, U: np.ndarray,
               outside: np.ndarray | None = None) -> str | None:
    """Why the joint plan X (M, N, 4), U (M, N-1, 2) (the robot's row first, the others' its
    prediction of them) may not steer the robot from the measured joint state x (M, 4), or None
    when it may. A plan of the robot alone, (1, N, 4) and (1, N-1, 2), is checked against the
    others at constant velocity (what it was planned around). `outside` (K, N, 4): the predicted
    trajectories of vehicles left out of the game, each taken as large as the largest in it,
    which the robot's plan must keep clear of too."""
    M, N = spec.n_players, spec.n_knots
    X, U = np.asarray(X, float), np.asarray(U, float)
    if X.shape[:1] == (1,) and U.shape[:1] == (1,) and M > 1:
        X = np.concatenate([X, constant_velocity_predictions(x[1:], N, spec.dt)])
        U = np.concatenate([U, np.zeros((M - 1, N - 1, 2))])
    if X.shape != (M, N, 4) or U.shape != (M, N - 1, 2):
        return f"a plan of shapes {X.shape} and {U.shape}, expected {(M, N, 4)} and {(M, N - 1, 2)}"
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        return "a plan with NaN or infinite values"
    if np.max(np.abs(X[:, 0] - x)) > START_TOL * max(1.0, float(np.max(np.abs(x)))):
        return "a plan that does not start at the measured state"
    b = spec.bounds
    if (np.any(np.abs(U[..., 0]) > b.yaw_rate_max + BOUND_TOL) or np.any(U[..., 1] > b.accel_max + BOUND_TOL)
            or np.any(U[..., 1] < b.accel_min - BOUND_TOL)):
        return "controls past the bounds"
    rolled = dynamics.rollout(x, U, spec.dt)
    if np.max(np.linalg.norm(rolled[..., :2] - X[..., :2], axis=-1)) > DYNAMICS_TOL_M:
        return "states that are not the rollout of their controls"
    robot = rolled[0]
    if np.any(robot[:, 3] < -BOUND_TOL) or np.any(robot[:, 3] > b.speed_max + BOUND_TOL):
        return "speeds past the bounds"
    if leaves_road(spec, robot):
        return f"the robot {float(np.max(past_edge(spec, robot))):.2f} m off the road"
    outside = np.zeros((0, N, 4)) if outside is None else np.asarray(outside, float)
    for paths, radii, whose in ((rolled[1:], spec.radii[1:], "a vehicle's"),
                                (outside, [max(spec.radii)] * len(outside), "a vehicle out of the game's")):
        if len(paths):
            d = np.linalg.norm(paths[:, :, :2] - robot[None, :, :2], axis=-1) - spec.radii[0] - np.asarray(radii, float)[:, None]
            if np.min(d) < -ROAD_TOL_M:
                return f"the robot {-float(np.min(d)):.2f} m into {whose} predicted disk"
    return None


def past_edge(spec: GameSpec, robot: np.ndarray) -> np.ndarray:
    """(N,) [m] how far the robot's disk is past a road edge in each of its states (N, 4)
    (negative: inside the road by that much)."""
    r = spec.radii[0]
    low, _ = spec.road.lower(robot[:, 0])
    return np.maximum(low - (robot[:, 1] - r), robot[:, 1] + r - spec.road.y_max)


def leaves_road(spec: GameSpec, robot: np.ndarray) -> bool:
    """Whether the robot's states (N, 4) take its disk off the road: a robot measured past an
    edge (a lane that closes under it) may take the game's recovery knots to come back, but
    never go further off than it starts."""
    off = past_edge(spec, robot)
    return bool(np.max(off) > max(ROAD_TOL_M, off[0] + ROAD_TOL_M))


def minimal_risk(spec: GameSpec, x: np.ndarray, radii: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The robot's control (2,) now and the states (N, 4) of the minimal-risk manoeuvre from the
    joint state x (M, 4) (the robot first; M may be more than the game's players, with their
    `radii` (M,) [m], default the spec's): brake in the lane (see the module's docstring), the
    same law applied at every knot."""
    U, X = minimal_risk_plan(spec, x, radii)
    return U[0].copy(), X


def minimal_risk_plan(spec: GameSpec, x: np.ndarray, radii: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The minimal-risk manoeuvre's controls (N-1, 2) and states (N, 4), as `minimal_risk`."""
    radii = np.asarray(spec.radii if radii is None else radii, float)
    hard = _car_ahead_too_near(spec, x, BRAKE_DECEL, radii) or _road_narrows_ahead(spec, x[0], BRAKE_DECEL)
    decel = -spec.bounds.accel_min if hard else BRAKE_DECEL
    pace = None if hard else _pace_of_car_behind(spec, x, decel, radii)
    X, U = np.empty((spec.n_knots, 4)), np.empty((spec.n_knots - 1, 2))
    X[0] = x[0]
    for k in range(spec.n_knots - 1):
        U[k] = _braking_in_lane(spec, X[k], decel)
        if pace is not None:
            U[k, 1] = float(np.clip((pace - X[k, 3]) / spec.dt, -decel, spec.bounds.accel_max))
        X[k + 1] = dynamics.step(X[k], U[k], spec.dt)
    return U, X


def _braking_in_lane(spec: GameSpec, s: np.ndarray, decel: float) -> np.ndarray:
    """The control (2,) from the robot's state s (4,): heading back along the road toward its
    lane's centre (onto the road if past an edge), braking at decel [m/s^2] to a stop, not past it."""
    b, r, road = spec.bounds, spec.radii[0], spec.road
    low = _lowest_edge_ahead(spec, s, decel)  # a lane that closes before the robot stops is left
    target_y = float(s[1])
    if road.lane_width:
        # the centre of the lane the robot is in (of the lanes above the base, on the road here)
        lane = np.floor((s[1] - road.y_base) / road.lane_width)
        target_y = float(road.y_base + (lane + 0.5) * road.lane_width)
    if low + r <= road.y_max - r:
        target_y = float(np.clip(target_y, low + r, road.y_max - r))
    v = max(float(s[3]), 0.0)
    e = target_y - float(s[1])
    # a heading h straightens at turn rate w over v h^2 / (2 w) of lateral travel; near the
    # centre a linear law a quarter as fast as the heading's own loop, which it then settles on
    gain, vm = HEADING_GAIN_DT / spec.dt, max(v, 1.0)
    heading = float(np.sign(e) * min(HEADING_MAX, np.sqrt(2.0 * TURN_SHARE * b.yaw_rate_max * abs(e) / vm),
                                     gain / (4.0 * vm) * abs(e)))
    yaw = float(np.clip(gain * (heading - np.arctan2(np.sin(s[2]), np.cos(s[2]))), -b.yaw_rate_max, b.yaw_rate_max))
    return np.array([yaw if v > 0.0 else 0.0, max(-min(decel, v / spec.dt), b.accel_min)])


def _lowest_edge_ahead(spec: GameSpec, s: np.ndarray, decel: float) -> float:
    """[m] the highest the road's lower edge comes from the robot's state s (4,) to where it
    stops braking at decel [m/s^2] (a radius on)."""
    v = max(float(s[3]), 0.0)
    xs = float(s[0]) + np.linspace(0.0, v * v / (2.0 * decel) + spec.radii[0], 16)
    return float(np.max(spec.road.lower(xs)[0]))


def _road_narrows_ahead(spec: GameSpec, s: np.ndarray, decel: float) -> bool:
    """Whether the road's lower edge comes up under the robot's disk before it stops braking at
    decel [m/s^2]: a lane closing ahead, the bound's braking then buys the most room."""
    return _lowest_edge_ahead(spec, s, decel) > float(s[1]) - spec.radii[0] + ROAD_TOL_M


def _pace_of_car_behind(spec: GameSpec, x: np.ndarray, decel: float, radii: np.ndarray) -> float | None:
    """The speed [m/s] to keep for the vehicles behind within the robot's width plus their own
    that would come within the radii (and a metre) over the horizon, at constant speed, if the
    robot braked at `decel` [m/s^2]; None when none would."""
    s, r = x[0], radii[0]
    T = (spec.n_knots - 1) * spec.dt
    v = max(float(s[3]), 0.0)
    t_stop = min(T, v / decel)
    braking = v * t_stop - 0.5 * decel * t_stop ** 2  # [m] the robot's travel over the horizon
    pace = None
    for k in range(1, len(x)):
        o, rk = x[k], radii[k]
        if o[0] < s[0] and abs(o[1] - s[1]) < r + rk:
            if max(float(o[3]), 0.0) * T - braking > s[0] - o[0] - r - rk - 1.0:
                pace = max(pace or 0.0, min(float(o[3]), spec.bounds.speed_max))
    return pace


def _car_ahead_too_near(spec: GameSpec, x: np.ndarray, decel: float, radii: np.ndarray) -> bool:
    """Whether a vehicle ahead within the robot's width plus its own is nearer than the robot's
    stopping distance at `decel` [m/s^2] plus the radii."""
    s, r = x[0], radii[0]
    for k in range(1, len(x)):
        o, rk = x[k], radii[k]
        if o[0] > s[0] and abs(o[1] - s[1]) < r + rk:
            closing = max(float(s[3]) - max(float(o[3]), 0.0), 0.0)
            if o[0] - s[0] - r - rk < closing ** 2 / (2.0 * decel) + 1.0:
                return True
    return False
