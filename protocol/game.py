"""The trajectory game: problem data as frozen types, validated on construction.

Shapes (players axis first, then time): x0 (M, 4), theta (M, 3), X (M, N, 4), U (M, N-1, 2).
State (px [m], py [m], heading [rad], speed [m/s]); control (yaw rate [rad/s], accel [m/s^2]).
theta per player = (desired speed [m/s], desired lateral position [m], aggressiveness [-]).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property, lru_cache

import numpy as np

PARAM_NAMES = ("speed", "lane", "aggressiveness")


class InvalidGame(ValueError):
    """A caller mistake in the game data: the message names the offending field."""


def _array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidGame(f"{name}: not a numeric array ({exc})") from None
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InvalidGame(f"{name}: shape {arr.shape}, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise InvalidGame(f"{name}: contains NaN or infinite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Step:
    """A smooth (cubic smoothstep) rise of the road's lower edge by `height` [m] between
    longitudinal positions `x_start` and `x_end` [m]; a negative height lowers it."""

    x_start: float
    x_end: float
    height: float

    def __post_init__(self):
        if not (np.isfinite(self.x_start) and np.isfinite(self.x_end) and np.isfinite(self.height)):
            raise InvalidGame(f"road step: need finite values, got {self}")
        if not self.x_end > self.x_start:
            raise InvalidGame(f"road step: x_end must be after x_start, got {self.x_start} to {self.x_end}")


@dataclass(frozen=True)
class Road:
    """Straight road along +x. Upper edge y_max [m]; lower edge y_base [m] plus the steps,
    which model an on-ramp's taper or an obstacle blocking a lane."""

    y_base: float
    y_max: float
    steps: tuple[Step, ...] = ()
    lane_width: float = 3.6  # [m]

    @lru_cache(maxsize=64)
    def lowest(self) -> float:
        """The lowest the lower edge gets anywhere [m]: y_base before the steps, and the edge
        over and after them (each step is monotone, but overlapping ones may dip between
        their ends, hence the 0.5 m grid)."""
        if not self.steps:
            return float(self.y_base)
        a = min(s.x_start for s in self.steps)
        b = max(s.x_end for s in self.steps)
        ends = [x for s in self.steps for x in (s.x_start, s.x_end)]
        px = np.concatenate([np.arange(a, b, 0.5), ends])
        return float(min(self.y_base, np.min(self.lower(px)[0])))

    def lower(self, px: np.ndarray, curvature: bool = False):
        """Lower edge [m] and its slope d(lower)/d(px) [-] at px [m], any shape; with
        curvature, also d^2(lower)/d(px)^2 [1/m] (0 outside the steps)."""
        y = np.full(np.shape(px), float(self.y_base))
        dy = np.zeros(np.shape(px))
        d2 = np.zeros(np.shape(px)) if curvature else None
        for s in self.steps:
            L = s.x_end - s.x_start
            t = np.clip((px - s.x_start) / L, 0.0, 1.0)
            tt = t * t
            y += s.height * (3.0 * tt - 2.0 * tt * t)
            dy += (6.0 * s.height / L) * (t - tt)  # zero where t is clipped
            if curvature:
                d2 += np.where((t > 0.0) & (t < 1.0), (6.0 * s.height / L**2) * (1.0 - 2.0 * t), 0.0)
        return (y, dy, d2) if curvature else (y, dy)


@dataclass(frozen=True)
class CostWeights:
    """Quadratic tracking weights on (lateral position [1/m^2], heading [1/rad^2],
    speed [s^2/m^2]) per knot and at the terminal knot, control weights on (yaw rate,
    acceleration), the proximity-penalty activation factor eta [-], and the penalty's lateral
    scale [-]: its distance is sqrt(dx^2 + (lateral_scale dy)^2) in the road's frame, so that
    above 1 a car in the next lane, driving alongside, is further off than one as far ahead in
    the same lane (1: the paper's Euclidean distance). Collisions stay Euclidean disks."""

    q: tuple[float, float, float] = (0.05, 1.0, 0.2)
    q_terminal: tuple[float, float, float] = (0.5, 5.0, 1.0)
    r: tuple[float, float] = (2.0, 0.2)
    # activation distance eta (r_v + r_mu): 6.6 m for two 1.1 m cars; a narrower zone identifies
    # speeds better but lets drivers that each follow their own equilibrium pass too close
    eta: float = 3.0
    lateral_scale: float = 1.0


@dataclass(frozen=True)
class Bounds:
    """Control and speed bounds: |yaw rate| <= yaw_rate_max [rad/s],
    accel in [accel_min, accel_max] [m/s^2], speed in [0, speed_max] [m/s]."""

    yaw_rate_max: float = 0.5
    accel_min: float = -6.0
    accel_max: float = 3.0
    speed_max: float = 45.0


@dataclass(frozen=True)
class GameSpec:
    """What is fixed for a family of games: horizon, time step, players' radii, road,
    weights and bounds. M = len(radii) players; player 0 is the robot by convention."""

    radii: tuple[float, ...]  # collision radius per player [m]
    road: Road
    n_knots: int = 21  # N knots including the initial state
    dt: float = 0.15  # [s]
    weights: CostWeights = field(default_factory=CostWeights)
    bounds: Bounds = field(default_factory=Bounds)
    # knots over which a collision or road-edge violation present in x0 must be undone
    # (see GameProblem.relaxation); 0, the default, holds every knot to the exact constraints
    recovery_knots: int = 0
    # per player, a factor [-] on the lateral tracking weights q[0] and q_terminal[0] (how
    # firmly the player holds its lane); empty: 1 for everyone
    lane_weights: tuple[float, ...] = ()
    # per player, a margin [m] its disk keeps from the road's edges beyond its radius (the
    # robot's plan keeps one); empty: 0 for everyone. Collisions keep the radii alone
    road_margins: tuple[float, ...] = ()

    def __post_init__(self):
        if len(self.radii) < 1 or any(not np.isfinite(r) or r <= 0 for r in self.radii):
            raise InvalidGame(f"radii: need positive finite radii, got {self.radii}")
        if int(self.n_knots) != self.n_knots or self.n_knots < 2:
            raise InvalidGame(f"n_knots: need an integer >= 2, got {self.n_knots}")
        if not np.isfinite(self.dt) or self.dt <= 0:
            raise InvalidGame(f"dt: need a positive time step [s], got {self.dt}")
        if not self.road.y_max > self.road.y_base:
            raise InvalidGame("road: y_max must exceed y_base")
        w = self.weights
        vals = (*w.q, *w.q_terminal, *w.r, w.eta)
        if any(not np.isfinite(v) or v < 0 for v in vals) or min(w.r) <= 0:
            raise InvalidGame("weights: need finite weights >= 0 and control weights > 0")
        if not (np.isfinite(w.lateral_scale) and 1.0 <= w.lateral_scale <= 10.0):
            raise InvalidGame(f"weights.lateral_scale: need a number from 1 to 10, got {w.lateral_scale}")
        k = self.recovery_knots
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise InvalidGame(f"recovery_knots: need an integer >= 0, got {k!r}")
        lw = self.lane_weights
        if lw and (len(lw) != len(self.radii) or any(not np.isfinite(v) or v <= 0 for v in lw)):
            raise InvalidGame(f"lane_weights: need one positive finite factor per player or none, got {lw}")
        rm = self.road_margins
        if rm and (len(rm) != len(self.radii) or any(not np.isfinite(v) or not 0.0 <= v <= 5.0 for v in rm)):
            raise InvalidGame(f"road_margins: need one margin from 0 to 5 m per player or none, got {rm}")

    @property
    def n_players(self) -> int:
        return len(self.radii)

    @property
    def lane_factors(self) -> np.ndarray:
        """(M,) the factors of lane_weights, ones when it is empty."""
        return np.array(self.lane_weights, float) if self.lane_weights else np.ones(len(self.radii))

    def road_radii(self) -> np.ndarray:
        """(M,) [m] how far each player's centre keeps from the road's edges: radius plus margin."""
        r = np.asarray(self.radii, float)
        return r + np.asarray(self.road_margins, float) if self.road_margins else r


@dataclass(frozen=True)
class KeepOut:
    """Extra constraints on one player's positions: at knot k (1..N-1) its position p must
    satisfy (p - c)^T E (p - c) >= 1 for every region. centers (K, N-1, 2) [m],
    shapes E (K, N-1, 2, 2) symmetric positive definite [1/m^2]. Used for the robust
    planner's safety ellipses and for planning around fixed predictions."""

    player: int
    centers: np.ndarray
    shapes: np.ndarray

    def __post_init__(self):
        c = _array("keep_out.centers", self.centers, (None, None, 2))
        E = _array("keep_out.shapes", self.shapes, (c.shape[0], c.shape[1], 2, 2))
        if np.any(np.linalg.eigvalsh(0.5 * (E + np.swapaxes(E, -1, -2))) <= 0):
            raise InvalidGame("keep_out.shapes: matrices must be positive definite")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "shapes", E)


@dataclass(frozen=True)
class GameProblem:
    """One game to solve: spec, initial joint state x0 (M, 4) and parameters theta (M, 3)."""

    spec: GameSpec
    x0: np.ndarray
    theta: np.ndarray
    keep_out: KeepOut | None = None

    def __post_init__(self):
        M = self.spec.n_players
        x0 = _array("x0", self.x0, (M, 4))
        theta = _array("theta", self.theta, (M, 3))
        bad = np.flatnonzero(theta[:, 2] <= 0)
        if bad.size:
            raise InvalidGame(
                f"theta: aggressiveness must be > 0 (the potential reformulation needs it); "
                f"player(s) {bad.tolist()} have {theta[bad, 2].tolist()}"
            )
        if np.any(theta[:, 0] < 0):
            raise InvalidGame("theta: desired speed must be >= 0 [m/s]")
        ko = self.keep_out
        if ko is not None:
            if not 0 <= ko.player < M:
                raise InvalidGame(f"keep_out.player: {ko.player} is not a player index")
            if ko.centers.shape[1] != self.spec.n_knots - 1:
                raise InvalidGame(
                    f"keep_out.centers: {ko.centers.shape[1]} knots, expected {self.spec.n_knots - 1}"
                )
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "theta", theta)

    @cached_property
    def relaxation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """How far below zero the collision and road rows may be at knots 1..N-1 [m]:
        pairs (P, N-1) in np.triu_indices order, upper edge (M, N-1), lower edge (M, N-1);
        None when nothing is relaxed (recovery_knots 0, or x0 inside every constraint).

        A measured state carries noise: two cars stopped side by side start a few
        centimetres inside each other, which no control undoes within a knot, and on an
        infeasible problem the SQP ends in a failed line search. So a row may start as
        far below zero as x0 itself is, or as a car heading for a road edge may have to go
        (turning back at the yaw-rate bound); the allowance is held for the first half of
        `recovery_knots` (a stopped car needs that long to turn and move off) and fades
        out over the second half. Where x0 satisfies the constraints, as it normally does,
        every allowance is zero and the problem is the exact one. A solution's
        max_violation is measured against these rows, its min_clearance_m without them."""
        spec = self.spec
        M, T, K = spec.n_players, spec.n_knots - 1, spec.recovery_knots
        if K == 0:
            return None
        s = np.clip(2.0 * np.arange(1, T + 1) / K - 1.0, 0.0, 1.0)
        fade = 1.0 - s * s * (3.0 - 2.0 * s)  # (T,) smoothstep down from 1 to 0
        r = np.asarray(spec.radii)
        pi, pj = np.triu_indices(M, 1)
        d = np.linalg.norm(self.x0[pi, :2] - self.x0[pj, :2], axis=-1) - r[pi] - r[pj]
        r = spec.road_radii()
        low, slope = spec.road.lower(self.x0[:, 0])
        # turning along an edge at the yaw-rate bound takes a car heading into it the arc's
        # (1 - cos) radius further, the angle taken to the edge's own direction (a taper rises);
        # braking only shortens that
        reach = np.maximum(self.x0[:, 3], 0.0) / spec.bounds.yaw_rate_max
        up = self.x0[:, 2]  # the upper edge runs along the road
        down = self.x0[:, 2] - np.arctan(slope)
        y = self.x0[:, 1]
        to_upper = reach * (1.0 - np.cos(up)) * (np.sin(up) > 0)
        to_lower = reach * (1.0 - np.cos(down)) * (np.sin(down) < 0)
        out = tuple(np.maximum(0.0, -g)[:, None] * fade[None]
                    for g in (d, spec.road.y_max - r - (y + to_upper), y - to_lower - r - low))
        if not any(a.any() for a in out):
            return None
        for a in out:
            a.setflags(write=False)
        return out


def check_trajectories(spec: GameSpec, X, U) -> tuple[np.ndarray, np.ndarray]:
    """Validate a trajectory pair: X (M, N, 4), U (M, N-1, 2)."""
    M, N = spec.n_players, spec.n_knots
    return _array("X", X, (M, N, 4)), _array("U", U, (M, N - 1, 2))


def replace_checked(obj, **changes):
    """dataclasses.replace that refuses unknown field names, naming them."""
    names = {f.name for f in fields(obj)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise InvalidGame(f"unknown field(s) {unknown} for {type(obj).__name__}; known: {sorted(names)}")
    from dataclasses import replace

    return replace(obj, **changes)
