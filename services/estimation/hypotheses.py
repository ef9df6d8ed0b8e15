"""A mixture over driver hypotheses for each tracked vehicle: the game-playing driver of the
paper (the game's prediction at the belief), a lane-keeping driver that holds its speed
(constant velocity), and a lane-keeping driver whose observed acceleration fades (it is on its
way to a speed of its own: `services.planning.planner.fading_acceleration_predictions`), weighted by how
well each has predicted the vehicle so far. The paper's footnote proposes a multimodal belief;
this is a form of it with the game's Gaussian belief inside the first component.

Each step, every hypothesis' earlier predictions of the vehicle (made `1..max_lag` knots ago)
are compared with where the vehicle is now; a prediction made l knots ago is trusted to
`position_std_m * l`. The log-likelihoods add to each hypothesis' log-weight, the old evidence
fades toward the prior (`prior_game`) by `forgetting` per step (drivers change what they do),
and no weight falls below `floor`.
The published prediction is the mixture's mean: the weighted sum of the hypotheses'
trajectories, which is what minimises the expected squared error of a prediction.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

GAME, CONSTANT_VELOCITY, FADING_ACCELERATION = "game", "constant-velocity", "fading-acceleration"
HYPOTHESES = (GAME, CONSTANT_VELOCITY, FADING_ACCELERATION)


@dataclass(frozen=True)
class MixtureOptions:
    position_std_m: float = 0.02  # [m] per knot of lag: the trust in a prediction l knots old
    max_lag: int = 7  # [knots] the oldest prediction compared (about 1 s at 0.15 s knots)
    forgetting: float = 0.97  # per step, of the log-weights
    floor: float = 0.001  # no hypothesis' weight falls below this
    # a vehicle first seen is believed to keep its lane: the game has to earn its weight; the
    # rest is shared between holding its speed and its fading acceleration
    prior_game: float = 0.02
    prior_acceleration: float = 0.9

    def __post_init__(self):
        if not (self.position_std_m > 0 and self.max_lag >= 1 and 0 < self.forgetting <= 1
                and 0 <= self.floor < 1 / len(HYPOTHESES) and 0 < self.prior_game and 0 < self.prior_acceleration
                and self.prior_game + self.prior_acceleration < 1):
            raise ValueError("MixtureOptions: position_std_m > 0, max_lag >= 1, forgetting in (0, 1], "
                             f"floor in [0, {1 / len(HYPOTHESES):g}), prior_game and prior_acceleration > 0 "
                             "with a sum below 1")

    def prior_log_weights(self) -> np.ndarray:
        """(len(HYPOTHESES),) in HYPOTHESES' order."""
        g, a = self.prior_game, self.prior_acceleration
        return np.log(np.array([g, 1.0 - g - a, a]))


class DriverMixture:
    """Per vehicle id: the hypotheses' weights and their recent predictions."""

    def __init__(self, dt: float, options: MixtureOptions = MixtureOptions()):
        self.dt, self.options = dt, options
        self.log_w: dict[str, np.ndarray] = {}
        # id -> recent (t [s], {hypothesis: positions (N, 2) from t on, one per knot})
        self.history: dict[str, deque] = {}

    def weights(self, vid: str) -> np.ndarray:
        """(len(HYPOTHESES),) weights summing to 1; the prior's for a vehicle not seen yet."""
        lw = self.log_w.get(vid, self.options.prior_log_weights())
        w = np.exp(lw - lw.max())
        w /= w.sum()
        f = self.options.floor
        return f + (1.0 - f * len(w)) * w

    def observe(self, vid: str, t: float, position: np.ndarray) -> np.ndarray:
        """Weigh the hypotheses by their earlier predictions of `position` (2,) [m] at time t
        [s]; returns the new weights."""
        o = self.options
        score = np.zeros(len(HYPOTHESES))
        compared = 0
        for t0, preds in self.history.get(vid, ()):
            lag = (t - t0) / self.dt
            if not 0.5 <= lag <= o.max_lag + 0.5:
                continue
            sigma = o.position_std_m * lag
            for h, name in enumerate(HYPOTHESES):
                p = _at(preds[name], lag)
                score[h] -= float(np.sum((p - position) ** 2)) / (2.0 * sigma ** 2)
            compared += 1
        if compared:
            # old evidence fades toward the prior, not toward even weights: where the hypotheses
            # predict alike the prior stands; a mean over the lags compared, so that a vehicle
            # seen longer is not weighed harder
            prior = o.prior_log_weights()
            self.log_w[vid] = prior + o.forgetting * (self.log_w.get(vid, prior) - prior) + score / compared
        return self.weights(vid)

    def remember(self, vid: str, t: float, predictions: dict[str, np.ndarray]) -> None:
        """Each hypothesis' predicted positions (N, 2) [m] from time t on, one per knot."""
        h = self.history.setdefault(vid, deque(maxlen=self.options.max_lag + 2))
        h.append((t, {k: np.asarray(v, float)[:, :2] for k, v in predictions.items()}))

    def forget(self, vid: str) -> None:
        self.log_w.pop(vid, None)
        self.history.pop(vid, None)

    def blend(self, vid: str, trajectories: dict[str, np.ndarray]) -> np.ndarray:
        """The mixture's mean trajectory (N, 4): the hypotheses' trajectories weighted."""
        w = self.weights(vid)
        return sum(w[h] * np.asarray(trajectories[name], float) for h, name in enumerate(HYPOTHESES))


def observed_acceleration(times: np.ndarray, speeds: np.ndarray, window_s: float) -> float:
    """A vehicle's acceleration [m/s^2]: the least-squares slope of its speeds [m/s] at times
    [s] over the last window_s (a fit over several samples, since a difference of two noisy
    speeds is mostly noise); 0 with fewer than 3 samples."""
    t, v = np.asarray(times, float), np.asarray(speeds, float)
    keep = t >= t[-1] - window_s - 1e-9 if t.size else t.astype(bool)
    t, v = t[keep], v[keep]
    if t.size < 3:
        return 0.0
    dt = t - t.mean()
    return float(np.sum(dt * (v - v.mean())) / np.sum(dt * dt))


def _at(positions: np.ndarray, lag: float) -> np.ndarray:
    """The position (2,) `lag` knots into a prediction (N, 2), linear between knots."""
    k = min(max(lag, 0.0), positions.shape[0] - 1.0)
    lo = int(np.floor(k))
    hi = min(lo + 1, positions.shape[0] - 1)
    a = k - lo
    return (1.0 - a) * positions[lo] + a * positions[hi]
