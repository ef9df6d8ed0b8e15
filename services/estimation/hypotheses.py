"""A mixture over driver hypotheses for each tracked vehicle: the game-playing driver of the
paper (the game's prediction at the belief), a lane-keeping driver that holds its speed
(constant velocity), and a lane-keeping driver whose observed acceleration fades (it is on its
way to a speed of its own) and whose velocity across the road fades faster (it holds its lane:
`services.planning.planner.fading_acceleration_predictions`), weighted by how
well each has predicted the vehicle so far. The paper's footnote proposes a multimodal belief;
this is a form of it with the game's Gaussian belief inside the first component.

The weights are an exponentially weighted forecaster with fixed share (Hedge; Herbster and
Warmuth's tracking of the best expert) on the hypotheses' position errors over their 3 s
horizon. Every remembered prediction is scored at each observation that reaches into its
horizon, against where the vehicle is then, so a prediction's whole loss, weighted by the time
it stood for, arrives as its future is seen (a delayed, progressive feedback). The loss of a
knot is, by default, how many times worse in log its squared error is than the best
hypothesis' there (`loss="log"`, with a floor of `loss_floor_m2`): a ratio, so the weights
learn as fast on a highway whose errors are centimetres as on a merge whose errors are metres;
`loss="squared"` is the squared error itself. A hypothesis' log-weight falls by
`learning_rate` times its loss; then a share of the weight, `1 - exp(-dt / share_time_s)` over
a gap of dt, goes back to the prior, so that a driver who changes what he does is followed
within a few share times, and no weight falls below its prior times that share. The
forecaster keeps the weights' average loss within its regret bound of the best hypothesis
(`docs/design.md`); the published prediction is the mixture's mean.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GAME, CONSTANT_VELOCITY, FADING_ACCELERATION = "game", "constant-velocity", "fading-acceleration"
HYPOTHESES = (GAME, CONSTANT_VELOCITY, FADING_ACCELERATION)
LOSSES = ("log", "squared")


@dataclass(frozen=True)
class MixtureOptions:
    # [1 / s] per unit of loss: a prediction's mean loss over its horizon (in [1 / m^2] with the
    # squared loss) times the time it stood for [s]; these defaults were chosen by `lucidgames
    # fit-mixture` on calibration traffic (docs/results/replay.md)
    learning_rate: float = 1.0
    share_time_s: float = 30.0  # [s] the time constant of the weight shared back to the prior
    # a vehicle first seen is believed to keep its lane: the game has to earn its weight; the
    # rest is shared between holding its speed and its fading acceleration
    prior_game: float = 0.02
    prior_acceleration: float = 0.9
    loss: str = "log"  # a knot's loss: "log", ln((e^2 + floor) / (e_best^2 + floor)); "squared", e^2 [m^2]
    loss_floor_m2: float = 1e-5  # [m^2] errors below about its square root count as equal, with "log"

    def __post_init__(self):
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0 and np.isfinite(self.share_time_s)
                and self.share_time_s > 0 and 0 < self.prior_game and 0 < self.prior_acceleration
                and self.prior_game + self.prior_acceleration < 1 and self.loss in LOSSES
                and np.isfinite(self.loss_floor_m2) and self.loss_floor_m2 > 0):
            raise ValueError("MixtureOptions: learning_rate > 0, share_time_s > 0, prior_game and "
                             f"prior_acceleration > 0 with a sum below 1, loss one of {LOSSES}, loss_floor_m2 > 0")

    def prior(self) -> np.ndarray:
        """(len(HYPOTHESES),) in HYPOTHESES' order."""
        g, a = self.prior_game, self.prior_acceleration
        return np.array([g, 1.0 - g - a, a])


@dataclass
class _Track:
    """One vehicle's weights and its hypotheses' predictions whose horizon is still being seen."""

    weights: np.ndarray  # (len(HYPOTHESES),) summing to 1
    last_t: float | None = None  # [s] its last observation
    # (t [s] made, the time it stands for [s], (len(HYPOTHESES), N, 2) positions from t on, one per knot)
    pending: list = field(default_factory=list)


class DriverMixture:
    """Per vehicle id: the hypotheses' weights and their predictions still maturing."""

    def __init__(self, dt: float, options: MixtureOptions = MixtureOptions()):
        self.dt, self.options = dt, options
        self.tracks: dict[str, _Track] = {}

    def _track(self, vid: str) -> _Track:
        if vid not in self.tracks:
            self.tracks[vid] = _Track(self.options.prior())
        return self.tracks[vid]

    def weights(self, vid: str) -> np.ndarray:
        """(len(HYPOTHESES),) weights summing to 1; the prior's for a vehicle not seen yet."""
        tr = self.tracks.get(vid)
        return (self.options.prior() if tr is None else tr.weights).copy()

    def losses(self, vid: str, t: float, position: np.ndarray) -> np.ndarray:
        """(len(HYPOTHESES),) [s, or m^2 s with the squared loss] what the observation of
        `position` (2,) [m] at time t [s] costs each hypothesis: per remembered prediction whose
        horizon reaches t, its loss there (`MixtureOptions.loss`), times the share of its
        horizon since the last observation and the time it stands for."""
        tr = self.tracks.get(vid)
        loss = np.zeros(len(HYPOTHESES))
        if tr is None or tr.last_t is None or not t > tr.last_t:
            return loss
        seen = t - tr.last_t
        live = [p for p in tr.pending if 0.0 < (t - p[0]) / self.dt <= p[2].shape[1] - 1 + 1e-9]
        if not live:
            return loss
        made = np.array([p[0] for p in live])
        stands = np.array([p[1] for p in live])
        P = np.stack([p[2] for p in live])  # (K, H, N, 2)
        horizon = P.shape[2] - 1
        lag = np.minimum((t - made) / self.dt, horizon)
        lo = np.floor(lag).astype(int)
        hi = np.minimum(lo + 1, horizon)
        a = (lag - lo)[:, None, None]
        k = np.arange(len(live))
        at = (1.0 - a) * P[k, :, lo] + a * P[k, :, hi]  # (K, H, 2)
        sq = np.sum((at - position) ** 2, axis=-1)  # (K, H)
        if self.options.loss == "log":
            floor = self.options.loss_floor_m2
            sq = np.log((sq + floor) / (sq.min(axis=1, keepdims=True) + floor))
        share = stands * np.minimum(seen, t - made) / (horizon * self.dt)
        return share @ sq

    def observe(self, vid: str, t: float, position: np.ndarray) -> np.ndarray:
        """Weigh the hypotheses by their remembered predictions of `position` (2,) [m] at time t
        [s]; returns the new weights."""
        o = self.options
        tr = self._track(vid)
        if tr.last_t is not None and not t > tr.last_t:
            return tr.weights.copy()
        loss = self.losses(vid, t, np.asarray(position, float))
        if tr.last_t is not None:
            lw = np.log(tr.weights) - o.learning_rate * loss
            w = np.exp(lw - lw.max())
            w /= w.sum()
            share = 1.0 - np.exp(-(t - tr.last_t) / o.share_time_s)
            tr.weights = (1.0 - share) * w + share * o.prior()
        tr.last_t = t
        tr.pending = [p for p in tr.pending if (t - p[0]) / self.dt < p[2].shape[1] - 1 - 1e-9]
        return tr.weights.copy()

    def remember(self, vid: str, t: float, predictions: dict[str, np.ndarray]) -> None:
        """Each hypothesis' predicted positions (N, 2) [m] from time t on, one per knot."""
        tr = self._track(vid)
        made = [p[0] for p in tr.pending]
        stands = self.dt if not made or not t > made[-1] else min(t - made[-1], self.dt * 4)
        P = np.stack([np.asarray(predictions[h], float)[:, :2] for h in HYPOTHESES])
        tr.pending.append((t, stands, P))

    def forget(self, vid: str) -> None:
        self.tracks.pop(vid, None)

    def blend(self, vid: str, trajectories: dict[str, np.ndarray]) -> np.ndarray:
        """The mixture's mean trajectory (N, 4): the hypotheses' trajectories weighted."""
        w = self.weights(vid)
        return sum(w[h] * np.asarray(trajectories[name], float) for h, name in enumerate(HYPOTHESES))


# [m/s^2] the spread of the accelerations drivers hold, as a prior: a slope read from few or
# noisy speeds is shrunk toward 0 by how little its samples support it (docs/results/replay.md)
ACCEL_PRIOR_STD = 0.1


def observed_acceleration(times: np.ndarray, speeds: np.ndarray, window_s: float,
                          prior_std: float | None = ACCEL_PRIOR_STD) -> float:
    """A vehicle's acceleration [m/s^2] from its speeds [m/s] at times [s] over the last
    window_s: the least-squares slope (a fit over several samples, since a difference of two
    noisy speeds is mostly noise), as the posterior mean under a normal prior of mean 0 and
    std `prior_std` given the slope's variance from the fit's residuals (None: the slope
    itself); 0 with fewer than 3 samples."""
    t, v = np.asarray(times, float), np.asarray(speeds, float)
    keep = t >= t[-1] - window_s - 1e-9 if t.size else t.astype(bool)
    t, v = t[keep], v[keep]
    if t.size < 3:
        return 0.0
    dt = t - t.mean()
    sxx = float(np.sum(dt * dt))
    slope = float(np.sum(dt * (v - v.mean())) / sxx)
    if prior_std is None:
        return slope
    res = v - v.mean() - slope * dt
    var = float(np.sum(res * res)) / (t.size - 2) / sxx
    return slope * prior_std ** 2 / (prior_std ** 2 + var)
