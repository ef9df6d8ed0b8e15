"""LUCIDGames' parameter estimator (paper Algorithm 1) around the pure UKF parts.

The belief is Gaussian over theta = (speed [m/s], lane [m], aggressiveness [-]) of every
agent (players 1..M-1), q = 3(M-1). Process model: random walk (with `forgetting`, older
information discounted as well). Measurement model: for each
sigma point, the game at the previous observed state x_{t-1} with the agents' parameters set
to that sigma point (the robot's own parameters are known), and every agent's first control
applied for one step; only the agents' states are measured (the robot's own are known).

Validity: a sigma point is projected onto the box speed in [0, speed_max], lane between the
road edges (less the radius), aggressiveness in [gamma_min, gamma_max] before its game is
solved; the filter keeps the unprojected points, so the unscented transform is unchanged
inside the box. With `sigma_box` each symmetric pair is brought inside the box instead, with
weights that keep the belief's mean and covariance exact (`ukf.sigma_points_in_box`). The
updated mean is projected onto the same box. `alphas` spreads each parameter's direction by its
own alpha.

Time: the measurement model runs for the time since the previous observation, in knots of the
game: each sigma point's agents under their first controls for the whole knots, then under the
next control for the rest of one, so a sensor at another period than the knots (0.1 s, jittered)
is measured as exactly as one at the knot period. Over k > 1 knots (up to `max_gap_steps`) the
process noise is taken k times and the measurement noise k times (conservative: an open-loop
prediction where the drivers replanned). A longer gap is bridged by the time update alone
(covariance + k Q, each variance at most the prior's, mean kept), and the next step measures
from the new state.

Failed sigma-point solves (no reply, or a solver status other than solved): the prediction of
a failed sigma point is replaced by that of the central one (that direction carries no
information this step); if the central one failed, the step does the time update only. The
counts are reported; no NaN ever enters the belief.

Innovation gating: when an agent's normalised innovation squared (NIS, its 4 measured states
against their predicted covariance) exceeds the chi-square quantile `nis_quantile`, that
agent's block of the updated covariance is scaled up by NIS / threshold (at most
`inflation_max`, never past the prior's variances). Why: a mean stuck where every sigma point
drives the same saturated control (an estimated desired speed so high that all of them
accelerate at the bound) has no sensitivity, hence no gain, however wrong the prediction; only a
wider spread brings points back where the observation tells them apart. With alpha below 1 the
points sit so near the mean that a widened block still leaves them all on the bound, so the
batch after a gate's widening spreads its points as alpha 1 does (`Belief.wide`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.workers import dynamics
from lucidgames.protocol.game import PARAM_NAMES, GameProblem, GameSpec
from lucidgames.protocol.solution import SolverOptions

from lucidgames.services.estimation.ukf import (SigmaPoints, UKFOptions, angle_residual, beyond_reach, linearized_update,
                                               measurement_update, moments, nearest_spd, sigma_points, sigma_points_in_box)


CENTRAL_FIRST_DISTANCE = 9.0  # squared Mahalanobis distance (3 standard deviations), see SigmaBatch.central_first


@dataclass(frozen=True)
class EstimatorOptions:
    # alpha 0.3 with the points in the box, relinearised updates and forgetting, chosen on
    # calibration seeds (docs/results/calibration.md); the paper's is alpha 1, box off, no
    # relinearisation, a random walk alone (PAPER_FILTER)
    ukf: UKFOptions = field(default_factory=lambda: UKFOptions(alpha=0.3))
    process_std: tuple[float, float, float] = (0.01, 0.004, 0.004)  # per step: [m/s], [m], [-]
    measurement_std: tuple[float, float, float, float] = (0.05, 0.05, 0.01, 0.05)  # [m] [m] [rad] [m/s]
    gamma_min: float = 0.05
    gamma_max: float = 20.0
    prior_speed: float = 20.0  # [m/s]
    prior_std: tuple[float, float, float] = (5.0, 3.6, 1.0)  # [m/s], [m], [-]
    prior_gamma: float = 1.5
    nis_quantile: float | None = 0.999  # None: no innovation gating
    inflation_max: float = 4.0  # [-] largest variance scale per step
    max_gap_steps: int = 4  # longest gap between observations [steps] a measurement bridges
    # the sigma points brought inside the parameters' box (ukf.sigma_points_in_box) instead of
    # projected onto it for their games
    sigma_box: bool = True
    # the sigma points' spread per parameter (desired speed, lane, aggressiveness), each an
    # alpha of UKFOptions; None: ukf.alpha for all
    alphas: tuple[float, float, float] | None = None
    # [-] per knot: older information discounted by this factor as well as process_std added
    # (van der Merwe's forgetting for parameter estimation); None: the random walk alone
    forgetting: float | None = 0.98
    # SQP iterations of each warm-started sigma-point game but the central one (None: the
    # solver's); no default, as it loses directions in the first updates (docs/results/replay.md)
    sigma_iterations: int | None = None
    # at most this many relinearisations of an update about its own posterior, each only where
    # that posterior lies beyond its sigma points' reach (iterated posterior linearisation)
    relinearizations: int = 2

    def __post_init__(self):
        if self.nis_quantile is not None and not 0.0 < self.nis_quantile < 1.0:
            raise ValueError(f"nis_quantile: need a probability in (0, 1) or None, got {self.nis_quantile}")
        if not (np.isfinite(self.inflation_max) and self.inflation_max >= 1.0):
            raise ValueError(f"inflation_max: need a finite scale >= 1, got {self.inflation_max}")
        if isinstance(self.max_gap_steps, bool) or not isinstance(self.max_gap_steps, int) or self.max_gap_steps < 1:
            raise ValueError(f"max_gap_steps: need an integer >= 1, got {self.max_gap_steps!r}")
        if self.alphas is not None and (len(self.alphas) != 3 or not all(0.0 < a <= 1.0 for a in self.alphas)):
            raise ValueError(f"alphas: need 3 spreads in (0, 1], got {self.alphas!r}")
        if self.sigma_iterations is not None and (isinstance(self.sigma_iterations, bool) or not
                                                  isinstance(self.sigma_iterations, int) or self.sigma_iterations < 1):
            raise ValueError(f"sigma_iterations: need an integer >= 1 or None, got {self.sigma_iterations!r}")
        if isinstance(self.relinearizations, bool) or not isinstance(self.relinearizations, int) or \
                not 0 <= self.relinearizations <= 5:
            raise ValueError(f"relinearizations: need an integer 0 to 5, got {self.relinearizations!r}")
        if self.forgetting is not None and not 0.0 < self.forgetting < 1.0:
            raise ValueError(f"forgetting: need a factor in (0, 1) or None, got {self.forgetting!r}")


# the paper's filter: a scene file's, and the built-in scenarios' with the others seen by
# position alone, where it predicted better on calibration seeds (docs/results/calibration.md)
PAPER_FILTER = EstimatorOptions(ukf=UKFOptions(alpha=1.0), process_std=(0.05, 0.02, 0.02), sigma_box=False,
                                relinearizations=0, forgetting=None)


@dataclass(frozen=True)
class Belief:
    mean: np.ndarray  # (q,)
    cov: np.ndarray  # (q, q)
    wide: bool = False  # the last update's gate widened it: the next sigma points sit as alpha 1 puts them


class ParameterSpace:
    """Layout of theta for the agents of one game spec."""

    def __init__(self, spec: GameSpec, opts: EstimatorOptions):
        self.spec, self.opts = spec, opts
        self.M = spec.n_players
        self.agents = list(range(1, self.M))
        self.q = 3 * len(self.agents)
        self.names = [f"agent{a}.{n}" for a in self.agents for n in PARAM_NAMES]
        r = max(spec.radii)
        road = spec.road
        low = road.lowest()
        lo = np.array([0.0, low + r, opts.gamma_min])
        hi = np.array([spec.bounds.speed_max, road.y_max - r, opts.gamma_max])
        self.lo, self.hi = np.tile(lo, len(self.agents)), np.tile(hi, len(self.agents))

    def project(self, vec: np.ndarray) -> np.ndarray:
        return np.clip(vec, self.lo, self.hi)

    def theta(self, vec: np.ndarray, robot_theta: np.ndarray) -> np.ndarray:
        """Full theta (M, 3): the robot's known row and the agents' from vec (q,)."""
        th = np.empty((self.M, 3))
        th[0] = robot_theta
        th[1:] = self.project(vec).reshape(-1, 3)
        return th

    def prior(self) -> Belief:
        o = self.opts
        road = self.spec.road
        centre = 0.5 * (max(road.y_base, 0.0) + road.y_max)
        mean = np.tile([o.prior_speed, centre, o.prior_gamma], len(self.agents))
        return Belief(mean, np.diag(np.tile(np.square(o.prior_std), len(self.agents))))


@dataclass(frozen=True)
class SigmaBatch:
    """The games of one estimator step and what is needed to finish it."""

    sigma: SigmaPoints
    jobs: tuple[GameJob, ...]
    x_prev: np.ndarray  # (M, 4)
    # per job: squared distance, in the metric of the belief, from its sigma point to the
    # parameters its warm start was solved for (inf: cold)
    warm_distance: tuple[float, ...] = ()
    metric: np.ndarray | None = None  # (q, q) the inverse covariance of that metric
    gap: float = 1  # knots of time from x_prev to the observation this batch is measured against

    @property
    def central_first(self) -> bool:
        """The central game's start is far off (cold, or the belief moved more than three
        standard deviations since): solve it alone first and start the others from it."""
        return bool(self.warm_distance) and self.warm_distance[0] > CENTRAL_FIRST_DISTANCE

    def rewarm(self, central: GameResult) -> "SigmaBatch":
        """The batch with every other job nearer to the central point than to its own start
        warm-started from the central game's solution (from the same state, unshifted)."""
        pts = self.sigma.points
        duals = None if central.dual_dynamics is None else (central.dual_dynamics, central.dual_inequality)
        jobs = [self.jobs[0]]
        dist = list(self.warm_distance)
        for i, j in enumerate(self.jobs[1:], 1):
            d = float((pts[i] - pts[0]) @ self.metric @ (pts[i] - pts[0]))
            if d < dist[i]:
                j = replace(j, warm_start=(central.X, central.U), warm_duals=duals)
                dist[i] = d
            jobs.append(j)
        return replace(self, jobs=tuple(jobs), warm_distance=tuple(dist))


@dataclass(frozen=True)
class EstimatorStep:
    belief: Belief
    trajectories: np.ndarray  # (2q+1, M, N, 4) sigma-point trajectories from x_prev (failed: central's)
    failed: int
    updated: bool
    inflated: tuple[int, ...] = ()  # agents whose covariance block the innovation gate widened
    why_not: str = ""  # why there was no measurement update, when there was none
    # per agent, the update's normalised innovation squared (chi-square of 4 degrees of freedom
    # where the model fits) and the share of each parameter's variance it removed (A, 3): near
    # 0 where the observation said nothing of it, as when the driver's controls sit on a bound
    nis: np.ndarray | None = None
    information: np.ndarray | None = None


class Estimator:
    def __init__(self, spec: GameSpec, robot_theta: np.ndarray, opts: EstimatorOptions = EstimatorOptions(),
                 solver: SolverOptions = SolverOptions()):
        self.space = ParameterSpace(spec, opts)
        self.spec, self.robot_theta, self.opts, self.solver = spec, np.asarray(robot_theta, float), opts, solver
        # a warm-started game beside the central one gets at most opts.sigma_iterations: the
        # step waits for its slowest game, and one unsolved is a direction without information
        cap = opts.sigma_iterations
        self.capped = solver if cap is None or cap >= solver.max_iterations else replace(solver, max_iterations=cap)
        self.Q = np.diag(np.tile(np.square(opts.process_std), len(self.space.agents)))
        self.R = np.diag(np.tile(np.square(opts.measurement_std), len(self.space.agents)))
        self.residual = angle_residual(np.arange(2, 4 * len(self.space.agents), 4))
        self.nis_threshold = None if opts.nis_quantile is None else float(chi2.ppf(opts.nis_quantile, 4))
        self.prior_var = np.diag(self.space.prior().cov).copy()
        if opts.max_gap_steps > spec.n_knots - 1:
            raise ValueError(f"max_gap_steps: {opts.max_gap_steps} is past the horizon of {spec.n_knots - 1} steps")

    def bridges(self, gap: float) -> bool:
        """Whether an observation `gap` knots of time after the previous one gets a measurement
        update (a fraction of a knot is measured too: a sensor faster than the game's knots)."""
        return 0 < gap <= self.opts.max_gap_steps

    def time_update(self, belief: Belief, gap: float) -> Belief:
        """The belief `gap` knots on without a measurement: the random walk's covariance added,
        each variance at most the prior's (a long silence is no reason to know less than nothing)."""
        return Belief(belief.mean.copy(), self.predicted_cov(belief.cov, gap, True), belief.wide)

    def predicted_cov(self, cov: np.ndarray, gap: float, capped: bool = False) -> np.ndarray:
        """(q, q) the belief's covariance `gap` knots on: cov + gap Q, or with `forgetting`
        lambda cov / lambda^gap + gap Q, so that the noise added shrinks as the belief sharpens.
        capped (always with forgetting): each variance at most the prior's."""
        f = self.opts.forgetting
        cov = nearest_spd((cov if f is None else cov * f ** -gap) + gap * self.Q)
        if f is None and not capped:
            return cov
        d = np.sqrt(np.minimum(1.0, self.prior_var / np.diag(cov)))
        return cov * d[:, None] * d[None, :]

    def batch(self, belief: Belief, x_prev: np.ndarray, step: int,
              warm: list | None = None, warm_points: np.ndarray | None = None, gap: int = 1,
              robot_theta: np.ndarray | None = None) -> SigmaBatch:
        """warm[i]: None, or ((X, U), duals or None) of sigma point i's previous game, shifted,
        solved for the parameters warm_points[i] (q,) (None: distances unknown, taken as 0).
        gap: steps from x_prev to the observation to come (see `bridges`). robot_theta (3,): the
        robot's objective in these games (default: the one the estimator was built with)."""
        robot_theta = self.robot_theta if robot_theta is None else np.asarray(robot_theta, float)
        if not self.bridges(gap):
            raise ValueError(f"estimator: a gap of {gap} steps is not bridged (max_gap_steps {self.opts.max_gap_steps})")
        cov = self.predicted_cov(belief.cov, gap)
        sp = self._points(belief.mean, cov, belief.wide)
        inv = np.linalg.inv(cov)
        return self._games(sp, x_prev, f"s{step}", warm, warm_points, inv, gap, robot_theta)

    def _points(self, mean: np.ndarray, cov: np.ndarray, wide: bool) -> SigmaPoints:
        ukf, alphas = self.opts.ukf, self.opts.alphas
        alphas = None if alphas is None else np.tile(alphas, len(self.space.agents))
        if wide:
            ukf, alphas = replace(ukf, alpha=1.0), None
        return (sigma_points_in_box(mean, cov, ukf, self.space.lo, self.space.hi, alphas) if self.opts.sigma_box
                else sigma_points(mean, cov, ukf, alphas))

    def _games(self, sp: SigmaPoints, x_prev: np.ndarray, prefix: str, warm, warm_points, inv: np.ndarray,
               gap: float, robot_theta: np.ndarray) -> SigmaBatch:
        jobs, dist = [], []
        for i, pt in enumerate(sp.points):
            pb = GameProblem(self.spec, x_prev, self.space.theta(pt, robot_theta))
            w = None if warm is None or i >= len(warm) else warm[i]  # None: cold start
            d = np.inf
            if w is not None:
                d = 0.0 if warm_points is None else float((pt - warm_points[i]) @ inv @ (pt - warm_points[i]))
            ws, wd = (None, None) if w is None else w
            jobs.append(GameJob(f"{prefix}-{i}", pb, ws, self.solver if i == 0 or ws is None else self.capped, wd))
            dist.append(d)
        return SigmaBatch(sp, tuple(jobs), np.asarray(x_prev, float), tuple(dist), inv, gap)

    def relinearized(self, b: SigmaBatch, step: "EstimatorStep", results: dict[str, GameResult],
                     k: int) -> SigmaBatch | None:
        """The games of the k-th relinearisation (1, 2, ...) of the update `step` that batch b's
        `results` gave: sigma points of step's belief, played from b's state, each warm-started
        from b's game of the same index. None where none is due: no update, a gated one, k past
        `relinearizations`, or a posterior within the reach of b's sigma points."""
        if (k > self.opts.relinearizations or not step.updated or step.inflated
                or not beyond_reach(b.sigma, step.belief.mean)):
            return None
        central = results[b.jobs[0].id]
        warm = []
        for j in b.jobs:
            r = results.get(j.id)
            r = r if r is not None and r.solved else central
            warm.append(((r.X, r.U), None if r.dual_dynamics is None else (r.dual_dynamics, r.dual_inequality)))
        sp = self._points(step.belief.mean, step.belief.cov, step.belief.wide)
        robot_theta = b.jobs[0].problem.theta[0]
        return self._games(sp, b.x_prev, f"{b.jobs[0].id.split('-')[0]}-r{k}", warm, b.sigma.points,
                           np.linalg.inv(step.belief.cov), b.gap, robot_theta)

    def finish(self, b: SigmaBatch, results: dict[str, GameResult], x_obs: np.ndarray,
               x_var: np.ndarray | None = None) -> EstimatorStep:
        """Measurement update with the observed state x_obs (M, 4); x_var (M, 4): how unsure
        each entry is beyond the measurement noise (rows seen by position alone), added to it."""
        agents = self.space.agents
        n = len(b.jobs)
        ok = [results.get(j.id) is not None and results[j.id].solved for j in b.jobs]
        sp = b.sigma
        prior = Belief(*moments(sp))
        N = self.spec.n_knots
        traj = np.empty((n, self.spec.n_players, N, 4))
        if not ok[0]:
            traj[:] = dynamics.rollout(b.x_prev, np.zeros((self.spec.n_players, N - 1, 2)), self.spec.dt)
            return EstimatorStep(prior, traj, n - sum(ok), False, why_not="the central sigma-point game failed")
        for i, j in enumerate(b.jobs):
            traj[i] = results[j.id].X if ok[i] else results[b.jobs[0].id].X
        chi = self._predicted(b, results, ok)
        z, R = self._measured(b, x_obs, x_var)
        upd = measurement_update(sp, chi, z, R, self.residual)
        if not (np.all(np.isfinite(upd.mean)) and np.all(np.isfinite(upd.cov))):
            return EstimatorStep(prior, traj, n - sum(ok), False, why_not="the update was not finite")
        nis = self.nis(self.residual(z[None, :], upd.predicted[None, :])[0], upd.innovation_cov)
        information = np.clip(1.0 - np.diag(upd.cov) / np.diag(prior.cov), 0.0, 1.0).reshape(len(agents), 3)
        cov, inflated = self._gate(upd.cov, nis)
        return EstimatorStep(Belief(self.space.project(upd.mean), cov, bool(inflated)), traj, n - sum(ok), True, inflated,
                             nis=nis, information=information)

    def finish_relinearized(self, b0: SigmaBatch, b: SigmaBatch, results: dict[str, GameResult], x_obs: np.ndarray,
                            x_var: np.ndarray | None, step: "EstimatorStep") -> "EstimatorStep | None":
        """The update of b0's prior again, by the regression over the relinearised batch b's
        `results`; `step` is the update before it, whose trajectories, innovation statistics
        and gate stand. None where b's central game failed or the update was not finite."""
        ok = [results.get(j.id) is not None and results[j.id].solved for j in b.jobs]
        if not ok[0]:
            return None
        mean, cov = moments(b0.sigma)
        z, R = self._measured(b, x_obs, x_var)
        upd = linearized_update(mean, cov, b.sigma, self._predicted(b, results, ok), z, R, self.residual)
        if not (np.all(np.isfinite(upd.mean)) and np.all(np.isfinite(upd.cov))):
            return None
        information = np.clip(1.0 - np.diag(upd.cov) / np.diag(cov), 0.0, 1.0).reshape(len(self.space.agents), 3)
        return replace(step, belief=Belief(self.space.project(upd.mean), upd.cov, step.belief.wide),
                       information=information)

    def _predicted(self, b: SigmaBatch, results: dict[str, GameResult], ok: list[bool]) -> np.ndarray:
        """(n, 4A) every sigma point's agents b.gap knots of time on under its controls, all at
        once: the whole knots, then the rest of one under the next control (held, as the game
        holds it); a failed game's point under the central game's controls."""
        agents, n = self.space.agents, len(b.jobs)
        full = int(np.floor(b.gap + 1e-9))
        rest = b.gap - full
        U = np.stack([(results[j.id] if ok[i] else results[b.jobs[0].id]).U[agents, : full + (rest > 0)]
                      for i, j in enumerate(b.jobs)])  # (n, A, knots, 2)
        nxt = np.broadcast_to(b.x_prev[agents], (n, len(agents), 4))
        for k in range(full):
            nxt = dynamics.step(nxt, U[:, :, k], self.spec.dt)
        if rest > 0:
            nxt = dynamics.step(nxt, U[:, :, full], rest * self.spec.dt)
        return nxt.reshape(n, 4 * len(agents))

    def _measured(self, b: SigmaBatch, x_obs: np.ndarray, x_var: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The agents' measured states (4A,) and their noise covariance (4A, 4A)."""
        agents = self.space.agents
        z = np.asarray(x_obs, float)[agents].ravel()
        # one observation's noise at least; an open-loop prediction over several knots, more
        R = max(1.0, b.gap) * self.R
        if x_var is not None:
            R = R + np.diag(np.asarray(x_var, float)[agents].ravel())
        return z, R

    def nis(self, nu: np.ndarray, S: np.ndarray) -> np.ndarray:
        """(A,) each agent's normalised innovation squared: its block of the innovation nu
        (4A,) against its block of the innovation covariance S (4A, 4A)."""
        out = np.empty(len(self.space.agents))
        for a in range(len(out)):
            m = slice(4 * a, 4 * a + 4)
            out[a] = float(nu[m] @ np.linalg.solve(S[m, m], nu[m]))
        return out

    def _gate(self, cov: np.ndarray, nis: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        """Widen the covariance block of every agent whose normalised innovation squared
        `nis` (A,) is implausible; see the module docstring."""
        if self.nis_threshold is None:
            return cov, ()
        scale = np.ones(len(cov))
        inflated = []
        for a, agent in enumerate(self.space.agents):
            if nis[a] > self.nis_threshold:
                p = slice(3 * a, 3 * a + 3)
                f = min(nis[a] / self.nis_threshold, self.opts.inflation_max)
                scale[p] = np.sqrt(np.clip(self.prior_var[p] / np.diag(cov)[p], 1.0, f))
                inflated.append(agent)
        if not inflated:
            return cov, ()
        return nearest_spd(scale[:, None] * cov * scale[None, :]), tuple(inflated)
