"""Tracked vehicles on a user's scene: vehicles known by id come and go; the game holds the
robot and its nearest vehicles on the road.

Each step the game's vehicles are chosen again: the robot, and the `players - 1` others nearest
to it among those on the described road. While the choice stays the same one coordinator core
carries on; when it changes a new core starts from what is known of each chosen vehicle (its
belief so far, or the prior from its first observation), and its first step measures nothing.
The belief is kept per id; a vehicle unseen for `drop_after_s` is forgotten. Vehicles left out
of the game are reported with the reason and predicted at constant velocity. With the scene's
`prediction = "mixture"` each vehicle's published prediction is the mixture of the game's,
constant velocity's and its fading acceleration's (`services.estimation.hypotheses`); a vehicle's
acceleration is read from its observed speeds over the last `ACCEL_WINDOW_S`.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import replace

import numpy as np

from lucidgames.protocol.game import Bounds
from lucidgames.protocol.messages import Observation

from .checks import check_advance, implausible
from .core import BatchSolver, CoordinatorCore, StepOutput
from lucidgames.services.estimation.estimator import Belief, ParameterSpace
from lucidgames.services.estimation.tracker import StateTracker
from lucidgames.services.estimation.hypotheses import CONSTANT_VELOCITY, FADING_ACCELERATION, GAME, HYPOTHESES, DriverMixture, observed_acceleration
from lucidgames.services.planning.planner import constant_velocity_predictions, fading_acceleration_predictions
from lucidgames.services.scene.scene_file import SceneConfig

DROP_AFTER_S = 1.0  # [s] a vehicle unseen this long is forgotten
OFF_ROAD_M = 1.0  # [m] past an edge (beyond the radius) a vehicle is not on the described road
# [s] a vehicle's acceleration is read from its speeds over this long, and fades with the time
# constant FADE_S over its prediction (both chosen on recorded traffic: docs/results/replay.md)
ACCEL_WINDOW_S = 1.2
FADE_S = 4.0
# [s] the time constant of the lane keeper's velocity across the road: drivers hold their lane,
# and a heading read off a sensor is partly noise (chosen on recorded traffic: docs/results/replay.md)
LATERAL_FADE_S = 0.5


class TrackedCoordinator:
    """A coordinator over vehicles known by id (observations with `ids`, or rows by position)."""

    players = None  # an observation may have any number of rows

    def __init__(self, scene: SceneConfig, method: str, solve_batch: BatchSolver, drop_after_s: float = DROP_AFTER_S,
                 deadline_s: float | None = None, pipeline: bool = False, deadline_share: float | None = None,
                 lead: bool = False):
        if method == "oracle":
            raise ValueError("method oracle needs the true parameters, which tracked traffic does not have")
        self.scene, self.method, self.solve_batch, self.drop_after_s = scene, method, solve_batch, drop_after_s
        # deadline_s, deadline_share, pipeline and lead: see CoordinatorCore
        self.deadline_s, self.deadline_share, self.pipeline, self.lead = deadline_s, deadline_share, pipeline, lead
        self.store: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # id -> (mean (3,), cov (3, 3))
        self.last_seen: dict[str, float] = {}
        self.last_x: dict[str, np.ndarray] = {}  # id -> its last plausible state (4,)
        self.speeds: dict[str, deque] = {}  # id -> its recent (t [s], speed [m/s])
        self.tracker = StateTracker()  # the heading and speed of vehicles observed by position alone
        self.core: CoordinatorCore | None = None
        self.core_ids: tuple[str, ...] = ()
        self.prev_step, self.prev_t = -1, None
        self.prev_received: float | None = None  # time.monotonic() [s] of the last observation taken
        self.robot_theta: np.ndarray | None = None
        self.mixture = DriverMixture(scene.dt) if scene.prediction == "mixture" else None
        self.bounds = scene.spec(1).bounds

    def fresh(self) -> "TrackedCoordinator":
        return TrackedCoordinator(self.scene, self.method, self.solve_batch, self.drop_after_s, self.deadline_s,
                                  pipeline=self.pipeline, deadline_share=self.deadline_share, lead=self.lead)

    def step(self, obs: Observation, on_control=None, received: float | None = None) -> StepOutput:
        """As `CoordinatorCore.step`, over the vehicles chosen for the game."""
        now = time.monotonic()
        received = now if received is None else min(received, now)
        check_advance(obs, self.prev_step, self.prev_t, None if self.prev_received is None else received - self.prev_received)
        ids = obs.ids if obs.ids is not None else tuple(str(i) for i in range(len(obs.x)))
        # without ids the rows are fixed and the first is the robot, as everywhere else
        robot = self.scene.robot.id if self.scene.robot.id is not None and obs.ids is not None else ids[0]
        if robot not in ids:
            raise ValueError(f"observation: the robot {robot!r} is not among the vehicles {list(ids)[:8]}")
        partial, obs = obs, self.tracker.complete(obs, ids, robot)
        x, odd = self._plausible(ids, obs)
        if robot in odd:
            raise ValueError(f"observation: the robot's state is implausible: {odd[robot]}")
        chosen, left_out = self._choose(robot, x)
        left_out += [(vid, f"implausible state, its track started anew: {why}") for vid, why in odd.items()]
        if self.core is None or set(chosen) != set(self.core_ids):
            self._start_core(chosen if self.core is None else self._keep_order(chosen))
        rows = np.stack([x[vid] for vid in self.core_ids])
        if self.mixture is not None:
            for vid in x:
                if vid != robot:
                    self.mixture.observe(vid, obs.t, x[vid][:2])
        if self.core.last is None:
            self.core.begin(*self._initial(rows, self.core.est.space))
        outside = np.array([x[v] for v in x if v not in chosen]).reshape(-1, 4)
        var = self.tracker.variances(partial, self.scene.dt, ids)
        var = None if var is None else var[[ids.index(v) for v in self.core_ids]]
        out = self.core.step(Observation(obs.scene, obs.step, obs.t, rows), on_control, received, outside, var)
        if self.scene.game_prediction == "sigma-mean":
            out = replace(out, prediction=sigma_mean_prediction(out, rows))
        straight = self._straight(x)
        if self.mixture is not None:
            hyps = {vid: {CONSTANT_VELOCITY: line} for vid, line in straight.items()}
            for vid, line in self._fading(x, obs.t).items():
                hyps[vid][FADING_ACCELERATION] = line
            out = replace(out, prediction=self._mixed(out.prediction, hyps, obs.t), weights=self._weights())
        self._remember(obs.t, x)
        self.prev_step, self.prev_t, self.prev_received = obs.step, obs.t, received
        others = tuple(v for v in x if v not in chosen)
        X_others = np.array([straight[v] for v in others]).reshape(len(others), self.scene.n_knots, 4)
        return replace(out, in_game=self.core_ids, out_of_game=tuple(left_out), others=(others, X_others))

    def interim_control(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, str]:
        """As `CoordinatorCore.interim_control`, from the robot's row (the minimal-risk manoeuvre
        then sees no car ahead: a step of its own follows at once, for the newest observation)."""
        ids = obs.ids if obs.ids is not None else tuple(str(i) for i in range(len(obs.x)))
        robot = self.scene.robot.id if self.scene.robot.id is not None and obs.ids is not None else ids[0]
        if self.core is None or robot not in ids:
            raise ValueError("observation: no step taken yet, or no robot among its vehicles")
        x = np.asarray(obs.x, float)[[ids.index(robot)]]
        return self.core.interim_for(x, float(obs.t))

    def _weights(self) -> np.ndarray:
        w = np.full((len(self.core_ids), len(HYPOTHESES)), np.nan)
        for i, vid in enumerate(self.core_ids[1:], start=1):
            w[i] = self.mixture.weights(vid)
        return w

    def _mixed(self, prediction: np.ndarray, kinematic: dict, t: float) -> np.ndarray:
        """The game's prediction (M, N, 4) with each other vehicle's row replaced by the
        mixture's mean; every vehicle's hypotheses (`kinematic`: id -> the lane keepers'
        trajectories) remembered for the next steps' weights (one left out of the game has
        constant velocity for the game's)."""
        out = prediction.copy()
        rows = {vid: i for i, vid in enumerate(self.core_ids) if i > 0}
        for vid, lines in kinematic.items():
            if vid == self.core_ids[0]:
                continue
            hyps = {GAME: prediction[rows[vid]] if vid in rows else lines[CONSTANT_VELOCITY], **lines}
            self.mixture.remember(vid, t, hyps)
            if vid in rows:
                out[rows[vid]] = self.mixture.blend(vid, hyps)
        return out

    def _fading(self, x: dict, t: float) -> dict[str, np.ndarray]:
        """Every plausible vehicle predicted with its acceleration fading (N, 4), by id."""
        ids = list(x)
        for vid in ids:
            hist = self.speeds.setdefault(vid, deque())
            while hist and t - hist[0][0] > ACCEL_WINDOW_S + 1e-9:
                hist.popleft()
            hist.append((t, float(x[vid][3])))
        states = np.array([x[v] for v in ids]).reshape(-1, 4)
        X = fading_lines(states, [self.speeds[v] for v in ids], self.bounds, self.scene.n_knots, self.scene.dt)
        return dict(zip(ids, X))

    def _straight(self, x: dict) -> dict[str, np.ndarray]:
        """Every plausible vehicle predicted at constant velocity (N, 4), by id."""
        ids = list(x)
        states = np.array([x[v] for v in ids]).reshape(-1, 4)
        return dict(zip(ids, constant_velocity_predictions(states, self.scene.n_knots, self.scene.dt)))

    def _plausible(self, ids, obs: Observation) -> tuple[dict, dict]:
        """(id -> state of the plausible vehicles, id -> why for the others); an implausible
        vehicle's track is forgotten, so that it starts anew when it is plausible again."""
        spec = self.scene.spec(1)
        x, odd = {}, {}
        for vid, row in zip(ids, obs.x):
            prev, seen = self.last_x.get(vid), self.last_seen.get(vid)
            why = implausible(spec, row[None], None if prev is None else prev[None],
                              None if seen is None else obs.t - seen)[0]
            if why:
                odd[vid] = why
                self.store.pop(vid, None)
                self.last_x.pop(vid, None)
                self.speeds.pop(vid, None)
                self.tracker.forget(vid)
                if self.mixture is not None:
                    self.mixture.forget(vid)
            else:
                x[vid] = np.asarray(row, float)
        return x, odd

    def _choose(self, robot: str, x: dict) -> tuple[tuple[str, ...], list[tuple[str, str]]]:
        """The robot and its nearest vehicles on the road; the others with why they are left out."""
        road, r = self.scene.road, self.scene.radius
        on, left_out = [], []
        for vid, s in x.items():
            if vid == robot:
                continue
            low = float(road.lower(np.array([s[0]]))[0][0])
            if s[1] - r < low - OFF_ROAD_M or s[1] + r > road.y_max + OFF_ROAD_M:
                left_out.append((vid, "off the described road"))
            else:
                on.append((float(np.linalg.norm(s[:2] - x[robot][:2])), vid))
        on.sort()
        k = self.scene.players - 1
        left_out += [(vid, f"beyond the game's {self.scene.players} vehicles") for _, vid in on[k:]]
        return (robot, *[vid for _, vid in on[:k]]), left_out

    def _keep_order(self, chosen: tuple[str, ...]) -> tuple[str, ...]:
        """The vehicles still chosen in the order they had, the new ones after them."""
        kept = [v for v in self.core_ids if v in chosen]
        return tuple(kept + [v for v in chosen if v not in kept])

    def _start_core(self, chosen: tuple[str, ...]) -> None:
        scene = self.scene
        spec = scene.spec(len(chosen))
        # with nobody else in the game there is nothing to estimate: the robot plans alone
        method = self.method if len(chosen) > 1 else "prior"
        self.core = CoordinatorCore(spec, np.zeros(3), method, self.solve_batch, estimator=scene.estimator,
                                    deadline_s=self.deadline_s, pipeline=self.pipeline,
                                    deadline_share=self.deadline_share, lead=self.lead)
        self.core_ids = chosen

    def _initial(self, x: np.ndarray, space: ParameterSpace) -> tuple[np.ndarray, Belief]:
        """The robot's objective (kept from its first observation on) and each chosen vehicle's
        belief so far, or its prior from this first observation; no correlation between them."""
        robot, prior = self.scene.initial(x, space)
        if self.robot_theta is None:
            self.robot_theta = robot
        mean, cov = prior.mean.copy(), prior.cov.copy()
        for k, vid in enumerate(self.core_ids[1:]):
            if vid in self.store:
                b = slice(3 * k, 3 * k + 3)
                mean[b], cov[b, :] = self.store[vid][0], 0.0
                cov[:, b] = 0.0
                cov[b, b] = self.store[vid][1]
        return self.robot_theta, Belief(space.project(mean), cov)

    def _remember(self, t: float, seen: dict) -> None:
        if self.core.estimates or self.core.method == "prior":
            b = self.core.belief
            for k, vid in enumerate(self.core_ids[1:]):
                self.store[vid] = (b.mean[3 * k: 3 * k + 3].copy(), b.cov[3 * k: 3 * k + 3, 3 * k: 3 * k + 3].copy())
        for vid, s in seen.items():
            self.last_seen[vid], self.last_x[vid] = t, s
        for vid in [v for v, ts in self.last_seen.items() if t - ts > self.drop_after_s]:
            self.last_seen.pop(vid)
            self.last_x.pop(vid, None)
            self.speeds.pop(vid, None)
            self.store.pop(vid, None)
            self.tracker.forget(vid)
            if self.mixture is not None:
                self.mixture.forget(vid)

    def belief_view(self) -> tuple[list, list[str], np.ndarray, np.ndarray]:
        """Every tracked vehicle's belief by id (no correlation between vehicles is served)."""
        ids = sorted(self.store)
        names = [f"{vid}.{n}" for vid in ids for n in ("speed", "lane", "aggressiveness")]
        mean = np.concatenate([self.store[v][0] for v in ids]) if ids else np.zeros(0)
        cov = np.zeros((3 * len(ids), 3 * len(ids)))
        for k, vid in enumerate(ids):
            cov[3 * k: 3 * k + 3, 3 * k: 3 * k + 3] = self.store[vid][1]
        return ids, names, mean, cov


def fading_lines(states: np.ndarray, speeds: list, bounds: Bounds, n_knots: int, dt: float) -> np.ndarray:
    """The fading-acceleration lane keeper's predictions (A, N, 4) of vehicles at states (A, 4),
    each one's acceleration read from its recent (t [s], speed [m/s]) samples in `speeds` (A
    sequences, the last at the state; 0 for a vehicle just seen)."""
    accel = np.zeros(len(speeds))
    for i, samples in enumerate(speeds):
        ts, vs = (np.array(a, float) for a in zip(*samples))
        accel[i] = np.clip(observed_acceleration(ts, vs, ACCEL_WINDOW_S), bounds.accel_min, bounds.accel_max)
    return fading_acceleration_predictions(states, accel, n_knots, dt, FADE_S, bounds.speed_max, LATERAL_FADE_S)


def sigma_mean_prediction(out: StepOutput, x: np.ndarray) -> np.ndarray:
    """The prediction (M, N, 4) with the others' rows the UKF-weighted mean of the sigma
    points' trajectories, each moved by where the mean missed the observed positions x (M, 4)
    at knot 0; the game's at the belief mean where there are none (a step without an update)."""
    if out.sigma_trajectories is None or out.sigma_weights is None:
        return out.prediction
    mean = np.einsum("s,smnk->mnk", out.sigma_weights, out.sigma_trajectories)
    mean[:, :, :2] += (x[:, :2] - mean[:, 0, :2])[:, None, :]
    pred = out.prediction.copy()
    pred[1:] = mean[1:]
    return pred
