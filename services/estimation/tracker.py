"""The physical state of vehicles a perception stack sees only by position.

A Kalman filter per vehicle (by id, or by row when the rows are fixed) over its position and
velocity in the road's frame, state s = (x, y, vx, vy), driven by white acceleration noise of
spectral densities `accel_psd` [m^2/s^3] along and across the road: the textbook
constant-velocity model. A row with its
heading and speed measured updates the filter with the velocity they give and passes through
unchanged (a full-state observation means what it always meant); a row with its position only
updates the filter with the position and its noise (the row's `position_std`, or the default),
and gets the filter's position, heading (the velocity's direction; the last one below
`HEADING_MIN_SPEED`) and speed. A vehicle first seen by position alone starts along the road
at `initial_speed` with a wide velocity variance, so its second detection sets its speed.

With `manoeuvre_psd` set (the default) the filter is an interacting multiple model (IMM) one,
Blom and Bar-Shalom's: a lane-keeping model (`accel_psd`) and a manoeuvring one with more
noise, mixed each step by a Markov chain that switches at `switch_rate` [1/s] and weighted by
how well each explains the detections. A steady car is tracked with the small noise and a lane
change with the large one, where one model must trade the lag of the first for the jitter of
the second.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from lucidgames.protocol.messages import Observation

UNMEASURED_VAR = 1e4  # [rad^2, m^2/s^2] an entry no sensor measured: no information
HEADING_MIN_SPEED = 1.0  # [m/s] below this the velocity's direction is noise: the last heading is kept


@dataclass(frozen=True)
class TrackerOptions:
    # [m^2/s^3] the lane-keeping model's white acceleration noise along and across the road (x, y):
    # cars on a road turn far less than they speed up, which keeps a heading read off noisy
    # positions steady; a lane change is the manoeuvring model's (chosen with it on recorded and
    # simulated traffic: docs/results/positions.md)
    accel_psd: tuple[float, float] = (0.1, 0.001)
    position_std: float = 0.1  # [m] a detection's noise when the observation gives none
    speed_std: float = 0.3  # [m/s] of a measured speed, as velocity along the measured heading
    initial_speed: float = 25.0  # [m/s] of a vehicle first seen by position alone
    initial_speed_std: float = 10.0  # [m/s]
    forget_after_s: float = 2.0  # [s] a track unseen this long starts anew
    # [m^2/s^3] the manoeuvring model's noise along and across the road; None: one model
    manoeuvre_psd: tuple[float, float] | None = (0.1, 0.2)
    switch_rate: float = 0.02  # [1/s] how often the IMM's Markov chain leaves its model
    initial_manoeuvre_prob: float = 0.1  # of a new track

    def __post_init__(self):
        vals = (*self.accel_psd, *(self.manoeuvre_psd or ()), self.position_std, self.speed_std,
                self.initial_speed_std, self.forget_after_s, self.switch_rate)
        if not (len(self.accel_psd) == 2 and (self.manoeuvre_psd is None or len(self.manoeuvre_psd) == 2)
                and all(np.isfinite(v) and v > 0 for v in vals) and np.isfinite(self.initial_speed)
                and self.initial_speed >= 0 and 0.0 < self.initial_manoeuvre_prob < 1.0):
            raise ValueError("TrackerOptions: accel_psd and manoeuvre_psd are pairs; they, position_std, "
                             "speed_std, initial_speed_std, forget_after_s and switch_rate must be finite and > 0, "
                             "initial_speed finite and >= 0, initial_manoeuvre_prob in (0, 1)")

    @property
    def models(self) -> tuple[tuple[float, float], ...]:
        return (self.accel_psd,) if self.manoeuvre_psd is None else (self.accel_psd, self.manoeuvre_psd)

    def initial_mu(self) -> np.ndarray:
        if self.manoeuvre_psd is None:
            return np.ones(1)
        return np.array([1.0 - self.initial_manoeuvre_prob, self.initial_manoeuvre_prob])


@dataclass
class Track:
    """A vehicle's filter: each of its r models' Gaussian over (x [m], y [m], vx [m/s], vy [m/s])
    and the models' probabilities; `s` and `P` are their mixture's mean and covariance."""

    t: float  # [s] of its last update
    ms: np.ndarray  # (r, 4) each model's state
    mP: np.ndarray  # (r, 4, 4)
    mu: np.ndarray  # (r,) each model's probability
    heading: float  # [rad] the last one given or read from the velocity
    seen: int = 1  # updates so far

    @cached_property
    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        return _mixed(self.mu, self.ms, self.mP)

    @property
    def s(self) -> np.ndarray:
        return self._moments[0]

    @property
    def P(self) -> np.ndarray:
        return self._moments[1]


@dataclass
class StateTracker:
    options: TrackerOptions = TrackerOptions()
    tracks: dict = field(default_factory=dict)

    def predict(self, key, t: float) -> Track | None:
        """The track of `key` moved on to time t [s] (not kept); None if there is none or it is
        past `forget_after_s`."""
        tr = self.tracks.get(key)
        if tr is None or t < tr.t or t - tr.t > self.options.forget_after_s:
            return None
        dt = t - tr.t
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        r = len(tr.mu)
        p = 0.0 if r == 1 else 1.0 - np.exp(-self.options.switch_rate * dt)
        Pi = (1.0 - p) * np.eye(r) + p / max(r - 1, 1) * (1.0 - np.eye(r))  # Pi[i, j]: from i to j
        c = Pi.T @ tr.mu
        W = Pi * tr.mu[:, None] / c[None, :]  # W[i, j]: the chance it was in i, now in j
        ms, mP = np.empty_like(tr.ms), np.empty_like(tr.mP)
        for j, psd in enumerate(self.options.models):
            x0, P0 = _mixed(W[:, j], tr.ms, tr.mP)
            ms[j], mP[j] = F @ x0, F @ P0 @ F.T + _white_acceleration(psd, dt)
        return Track(t, ms, mP, c, tr.heading, tr.seen)

    def update(self, key, t: float, row: np.ndarray, position_std: float | None = None) -> np.ndarray:
        """The row (4,) x, y, heading, speed, with NaN heading and speed filled from the track
        (a full row comes back as it was), once the track is updated with it."""
        o = self.options
        row = np.asarray(row, float)
        full = bool(np.all(np.isfinite(row)))
        sp = o.position_std if position_std is None or not position_std > 0 else float(position_std)
        z, H, R = self._measurement(row, full, sp)
        prior = self.predict(key, t)
        if prior is None:
            heading = float(row[2]) if full else 0.0
            v = float(row[3]) if full else o.initial_speed
            s = np.array([row[0], row[1], v * np.cos(heading), v * np.sin(heading)])
            vs = o.speed_std if full else o.initial_speed_std
            P = np.diag([sp ** 2, sp ** 2, vs ** 2, vs ** 2])
            mu = o.initial_mu()
            self.tracks[key] = Track(t, np.tile(s, (mu.size, 1)), np.tile(P, (mu.size, 1, 1)), mu, heading)
        else:
            ms, mP, loglik = np.empty_like(prior.ms), np.empty_like(prior.mP), np.empty(prior.mu.size)
            for j in range(prior.mu.size):
                S = H @ prior.mP[j] @ H.T + R
                K = np.linalg.solve(S, H @ prior.mP[j]).T
                nu = z - H @ prior.ms[j]
                ms[j] = prior.ms[j] + K @ nu
                Pj = (np.eye(4) - K @ H) @ prior.mP[j]
                mP[j] = 0.5 * (Pj + Pj.T)
                loglik[j] = -0.5 * (nu @ np.linalg.solve(S, nu) + np.linalg.slogdet(S)[1])
            w = prior.mu * np.exp(loglik - loglik.max())
            mu = np.maximum(w / w.sum(), 1e-9)  # no model is ever ruled out for good
            mu /= mu.sum()
            self.tracks[key] = Track(t, ms, mP, mu, prior.heading, prior.seen + 1)
        tr = self.tracks[key]
        if full:
            tr.heading = float(row[2])
            return row.copy()
        speed = float(np.hypot(tr.s[2], tr.s[3]))
        if speed >= HEADING_MIN_SPEED:
            tr.heading = float(np.arctan2(tr.s[3], tr.s[2]))
        return np.array([tr.s[0], tr.s[1], tr.heading, speed])

    def _measurement(self, row: np.ndarray, full: bool, sp: float):
        if not full:
            return row[:2], np.eye(2, 4), sp ** 2 * np.eye(2)
        vs = self.options.speed_std
        z = np.array([row[0], row[1], row[3] * np.cos(row[2]), row[3] * np.sin(row[2])])
        return z, np.eye(4), np.diag([sp ** 2, sp ** 2, vs ** 2, vs ** 2])

    def peek(self, obs: Observation) -> np.ndarray:
        """obs.x (M, 4) with the unmeasured headings and speeds of tracked rows (keyed as in
        `complete`) read off their tracks at obs.t, which stay as they were; NaN where untracked."""
        x = np.asarray(obs.x, float).copy()
        keys = obs.ids if obs.ids is not None else range(len(x))
        for i, k in enumerate(keys):
            tr = self.predict(k, float(obs.t)) if np.any(np.isnan(x[i, 2:])) else None
            if tr is not None:
                x[i, 2:] = tr.heading, float(np.hypot(tr.s[2], tr.s[3]))
        return x

    def variances(self, obs: Observation, dt: float, keys=None) -> np.ndarray | None:
        """(M, 4) how unsure each completed row's entries are beyond a measurement's noise (None
        when every row was measured in full): 0 for a measured row; for a row by position alone
        its track's variances, position from the filter and heading and speed from its
        velocity (speed along it, heading across it over the speed squared), with what the
        velocity's variance makes of a knot dt [s] added to the position's, since the games
        start from the track's estimate of the last state."""
        if not np.any(obs.positions_only):
            return None
        keys = list(keys if keys is not None else (obs.ids if obs.ids is not None else range(len(obs.x))))
        out = np.zeros((len(keys), 4))
        for i in np.flatnonzero(obs.positions_only):
            tr = self.tracks[keys[i]]  # `complete` made one for every row by position alone
            v = max(float(np.hypot(tr.s[2], tr.s[3])), HEADING_MIN_SPEED)
            u = np.array([tr.s[2], tr.s[3]]) / v  # along the velocity
            Pv = tr.P[2:, 2:]
            along, across = float(u @ Pv @ u), float(np.array([-u[1], u[0]]) @ Pv @ np.array([-u[1], u[0]]))
            pos = 0.5 * float(tr.P[0, 0] + tr.P[1, 1]) + dt ** 2 * 0.5 * (along + across)
            out[i] = (pos, pos, min(across / v ** 2, UNMEASURED_VAR), min(along, UNMEASURED_VAR))
        return out

    @contextlib.contextmanager
    def kept_if_refused(self):
        """The tracks as they were before the block if it raises ValueError (a refused
        observation); an update replaces a track, so a shallow copy keeps them."""
        kept = dict(self.tracks)
        try:
            yield
        except ValueError:
            self.tracks = kept
            raise

    def forget(self, key) -> None:
        self.tracks.pop(key, None)

    def complete(self, obs: Observation, keys=None, robot=0) -> Observation:
        """`obs` with every unmeasured heading and speed filled (rows keyed by `keys`, default
        the ids, else the row numbers), the tracks updated. A full row of a time not after its
        track's leaves the track alone; a row by position alone must be newer, and the robot's
        row (key `robot`, default row 0) must be full: ValueError otherwise."""
        keys = list(keys if keys is not None else (obs.ids if obs.ids is not None else range(len(obs.x))))
        x = np.asarray(obs.x, float)
        partial = obs.positions_only
        if robot in keys and partial[keys.index(robot)]:
            raise ValueError("observation: the robot's own heading and speed are needed (from its odometry)")
        t, std = float(obs.t), obs.position_std
        stale = [self.tracks[k].t >= t if k in self.tracks else False for k in keys]
        for i, k in enumerate(keys):
            if partial[i] and stale[i]:
                raise ValueError(f"observation: t = {t} s is not after {self.tracks[k].t} s, when vehicle {k!r} "
                                 "was last seen")
        out = x.copy()
        for i, k in enumerate(keys):
            if not stale[i]:
                out[i] = self.update(k, t, x[i], None if std is None else float(std[i]))
        return replace(obs, x=out) if np.any(partial) else obs


def _white_acceleration(psd: tuple[float, float], dt: float) -> np.ndarray:
    """(4, 4) the process noise over dt [s] of white accelerations of densities psd [m^2/s^3]
    along x and y."""
    Q = np.zeros((4, 4))
    for i, q in enumerate(psd):
        Q[i, i], Q[i, i + 2] = q * dt ** 3 / 3.0, q * dt ** 2 / 2.0
        Q[i + 2, i], Q[i + 2, i + 2] = q * dt ** 2 / 2.0, q * dt
    return Q


def _mixed(w: np.ndarray, ms: np.ndarray, mP: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean (4,) and covariance (4, 4) of Gaussians (r, 4), (r, 4, 4) mixed by weights w (r,)."""
    s = w @ ms
    d = ms - s
    return s, np.einsum("i,ijk->jk", w, mP + d[:, :, None] * d[:, None, :])
