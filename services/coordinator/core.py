"""The coordinator's core: each observation in, the robot's control and the prediction out.

`CoordinatorCore.step` is the whole step, top to bottom: check the observation, bridge missed
ones, let the method (`services.coordinator.methods`) estimate and plan, choose the control,
update the belief (after the control when the batch was solved ahead), and start the next
step's batch ahead. The methods return values; only the core assigns its state, which is in
named parts (`services.coordinator.state`). The Zenoh service around it is
`services.coordinator.service`; nothing here imports Zenoh.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import Observation
from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.estimation.estimator import Belief, EstimatorOptions, Estimator
from lucidgames.services.estimation.tracker import StateTracker
from lucidgames.services.planning.planner import constant_velocity_predictions, plan_constant_velocity
from lucidgames.services.planning.safety import (TimedPlan, check_plan, execution_spec, lockstep_spec, minimal_risk,
                                                  read_on)
from lucidgames.workers import dynamics
from lucidgames.workers.layout import shift_duals

from .checks import check_advance, checked_state, implausible
from .games import BatchSolver, Games, SolvedAhead
from .behind import DEFERRED, Behind, land, waiting
from .methods import METHODS as _STRATEGIES, Estimate, Plan, Planned, SeenSigma, StepContext
from .output import StepOutput
from .reselect import RESELECT_STEPS, Reselection
from .state import LastObservation, StepClock, WarmStarts

__all__ = ["BatchSolver", "CoordinatorCore", "LOOP_SOLVER", "METHODS", "StepOutput", "check_advance", "implausible"]

log = logging.getLogger(__name__)
METHODS = tuple(_STRATEGIES)
# Games in the loop are warm-started every 0.15 s and need their predictions only to well
# within the measurement noise (0.05 m): one or two SQP iterations a game instead of four or
# five (a real-time-iteration regime), and a game unsolved after 20 is handled as a failed one
# rather than stalling its batch. Half the pair curvature keeps the QPs convex far more often.
LOOP_SOLVER = SolverOptions(tol_stationarity=2e-2, tol_feasibility=1e-3, tol_complementarity=1e-4,
                            max_iterations=20, qp_tolerance=1e-6, pair_curvature=0.5)
PLAN_VIOLATION_LIMIT = 0.1  # [m] largest violation of a non-converged plan still kept as a warm start
# After this many steps in a row without a converged plan the robot plans alone around the
# others' constant-velocity predictions (0: never): two cars side by side where the road
# narrows, each yielding to the other in its own game, otherwise brake side by side
STUCK_STEPS = 2
# from the first observation x (M, 4) and the parameter space: the robot's objective (3,) and
# the prior belief (a scene file's, which may take both from what it first sees)
Initial = Callable[[np.ndarray, object], tuple[np.ndarray, Belief]]


class CoordinatorCore:
    """Consumes observations in order; `solve_batch` sends a list of games to the pool.

    State, each part assigned here only: `belief`; `warm` (where the next games start);
    `last` (the observation before); `clock` (this step's deadlines); `ahead` (the next step's
    batch, solved ahead on a thread of its own when `pipeline`); two counters."""

    def __init__(self, spec: GameSpec, robot_theta: np.ndarray, method: str, solve_batch: BatchSolver,
                 theta_true: np.ndarray | None = None, estimator: EstimatorOptions = EstimatorOptions(),
                 solver: SolverOptions = LOOP_SOLVER, stuck_steps: int = STUCK_STEPS,
                 reselect_steps: int = RESELECT_STEPS, initial: Initial | None = None,
                 deadline_s: float | None = None, pipeline: bool = False, deadline_share: float | None = None,
                 lead: bool = False):
        if method not in METHODS:
            raise ValueError(f"method: unknown {method!r}; choose one of {list(METHODS)}")
        if method == "oracle" and theta_true is None:
            raise ValueError("method oracle needs the true parameters")
        for name, v in (("stuck_steps", stuck_steps), ("reselect_steps", reselect_steps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: need an integer >= 0, got {v!r}")
        self._args = dict(spec=spec, robot_theta=robot_theta, method=method, solve_batch=solve_batch,
                          theta_true=theta_true, estimator=estimator, solver=solver, stuck_steps=stuck_steps,
                          reselect_steps=reselect_steps, initial=initial, deadline_s=deadline_s, pipeline=pipeline,
                          deadline_share=deadline_share, lead=lead)
        self.spec, self.method, self.solver = spec, method, solver
        self.plan_spec = execution_spec(spec) if lead else lockstep_spec(spec)
        self.strategy = _STRATEGIES[method]
        self.robot_theta = np.asarray(robot_theta, float)
        self.est = Estimator(spec, self.robot_theta, estimator, solver)
        self.theta_true = None if theta_true is None else np.asarray(theta_true, float)
        self.stuck_steps, self.initial = stuck_steps, initial
        self.games = Games(spec, solve_batch)
        self.reselection = Reselection(reselect_steps)
        # a sensor is taken to come at the knots' period until two observations tell its own
        self.clock = StepClock(deadline_s, deadline_share, spec.dt)
        self.belief = self.est.space.prior()
        self.warm = WarmStarts()
        self.last: LastObservation | None = None
        self.ahead = SolvedAhead(bool(pipeline) and self.strategy.pipelines and self.strategy.estimates)
        self.steps_planned = 0  # steps this coordinator has answered
        self.unsolved = 0  # steps in a row without a converged plan
        self.steering: TimedPlan | None = None  # the newest plan that passed the check
        # with observations at a sensor's own pace (lead), plans start where the robot will be
        # when their control reaches it: the last control applied over the expected latency
        self.lead = bool(lead)
        self.outside: np.ndarray | None = None  # (K, 4) this step's vehicles out of the game, at the plan's start
        self.latencies: list[float] = []  # [s] the last steps' control latencies
        self.applied = np.zeros(2)  # the control the robot applies until the next one
        self.tracker, self.x_var = StateTracker(), None  # rows seen by position alone; their variances
        # a step's batch solved ahead that was not in by its deadline: its update lands later
        self.behind: Behind | None = None
        self.seen: SeenSigma | None = None  # the newest sigma-point predictions

    @property
    def estimates(self) -> bool:
        return self.strategy.estimates

    @property
    def players(self) -> int:
        """The rows an observation must have."""
        return self.spec.n_players

    @property
    def prev_x(self) -> np.ndarray | None:
        return None if self.last is None else self.last.x

    @property
    def prev_step(self) -> int:
        return -1 if self.last is None else self.last.step

    @property
    def prev_t(self) -> float | None:
        return None if self.last is None else self.last.t

    @property
    def steps_ahead(self) -> int:
        """Steps whose batch was solved ahead."""
        return self.ahead.taken

    def belief_view(self) -> tuple[list, list[str], np.ndarray, np.ndarray]:
        """(agents, parameter names, mean (q,), covariance (q, q)) as served to clients; the
        oracle's are the true parameters, known exactly."""
        space = self.est.space
        if self.method == "oracle":
            return space.agents, space.names, self.theta_true[1:].ravel(), np.zeros((space.q, space.q))
        return space.agents, space.names, self.belief.mean, self.belief.cov

    def fresh(self) -> "CoordinatorCore":
        """A core as this one was built: a scene reset, without a restart."""
        return CoordinatorCore(**self._args)

    def begin(self, robot_theta: np.ndarray, belief: Belief) -> None:
        """The robot's objective (3,) and the prior belief, before the first step."""
        if self.last is not None:
            raise RuntimeError("begin: this core has taken observations already")
        self.robot_theta, self.belief = np.asarray(robot_theta, float), belief

    def plan_theta(self) -> np.ndarray:
        """(M, 3) the parameters the plan's game is solved at."""
        if self.method == "oracle":
            return self.theta_true
        return self.est.space.theta(self.belief.mean, self.robot_theta)

    def step(self, obs: Observation, on_control: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
             received: float | None = None, outside: np.ndarray | None = None,
             x_var: np.ndarray | None = None) -> StepOutput:
        """One observation's step. `on_control(step, u (2,), plan (N, 4))` hears of the control
        as soon as it is chosen (with a batch solved ahead, before the measurement update);
        `received` (time.monotonic() [s]) is when the observation came, the start of its
        deadline and of the control's latency (default: now). `outside` (K, 4): the states of
        vehicles left out of the game, which the plans are checked against and the minimal-risk
        manoeuvre sees, at constant velocity. `x_var` (M, 4): `tracker.variances` of rows filled upstream."""
        t0 = time.perf_counter()
        received = self.clock.start(received)
        elapsed = None if self.last is None or self.last.received is None else received - self.last.received
        with self.tracker.kept_if_refused():  # an observation refused leaves the tracks as they were
            partial, obs = obs, self.tracker.complete(obs)
            x = checked_state(self.spec, obs, self.prev_step, self.prev_t, self.prev_x, elapsed)
        self.x_var = self.tracker.variances(partial, self.spec.dt) if x_var is None else x_var
        if self.initial is not None and self.last is None:
            self.begin(*self.initial(x, self.est.space))
        plan_mean = self.belief.mean.copy() if self.estimates else None  # the plan's parameters
        gap = None if self.prev_x is None else self._knots_since(obs.t)
        self._bridge(gap)
        ahead = self.ahead.take(gap, self.prev_x, self.clock, self.est.bridges)
        # an earlier step's batch still out: its update lands if it is in; this step has none
        rest, landed = self._land_behind(float(obs.t))
        lead_s = self._expected_latency()
        x_plan = x if lead_s == 0.0 else self._moved_on(x, lead_s)
        self.outside = None if outside is None or not len(outside) else \
            dynamics.step(np.asarray(outside, float), np.zeros((len(outside), 2)), lead_s)
        # 1. estimate: the sigma-point games (the plan's riding along), the update unless solved ahead
        est: Estimate = self.strategy.estimate(self._context(x, x_plan, obs.step, float(obs.t), gap, ahead, rest))
        self._keep(est)
        # 2. plan, at the belief as it now is, and the control
        ctx = self._context(x, x_plan, obs.step, float(obs.t), gap, ahead, rest)
        planned: Planned = self.strategy.plan(ctx, est)
        hold = self.spec.dt if self.prev_t is None else float(obs.t) - self.prev_t  # [s] until the next observation
        u, plan, stuck, fallback = self._control(x_plan, float(obs.t) + lead_s, planned.plan, hold)
        control_s = time.monotonic() - received
        self.applied = np.asarray(u, float)
        if self.lead:
            self.latencies = (self.latencies + [control_s])[-5:]
        if on_control is not None:
            on_control(obs.step, u, plan)
        # 3. the update from the batch solved ahead, once it is in, waited for until the
        # step's deadline: past it the update lands at a later step (`_land_behind`)
        if est.pending is not None:
            got = est.pending.result(self.clock.step_due)
            if got is None:
                self.behind = Behind(ctx, est, obs.step, float(obs.t))
                est = replace(est, pending=None, update=DEFERRED)
            else:
                est = self.strategy.measure(ctx, est, got)
                self._keep(est)
        if landed is not None:
            est = replace(est, update=landed.update, inflated=landed.inflated, nis=landed.nis,
                          information=landed.information)
        self._seen(est, float(obs.t))
        reseeded = self.strategy.reseed(ctx, planned.plan, plan_mean, est)
        if reseeded is not None:
            self.warm = replace(self.warm, sigma=reseeded)
        # 4. this observation is the next one's baseline; the next step's batch starts now
        self.last = LastObservation(x, obs.step, float(obs.t), received)
        self.steps_planned += 1
        if gap is not None:
            self.clock.last_gap = gap
        self._solve_next_ahead(x, obs.step)
        out = self._output(obs, u, plan, stuck, planned, est, time.perf_counter() - t0, control_s)
        return replace(out, fallback=fallback) if fallback else out

    def _land_behind(self, t: float) -> tuple[str | None, Estimate | None]:
        """(why this step's estimator takes no games: None if it does, the update of an earlier
        step that landed now or None); see `services.coordinator.behind`."""
        d = self.behind
        if d is None:
            return None, None
        rest, est = land(d, self.strategy, self.est, self.games, t)
        if est is not None or rest != waiting(d):
            self.behind = None
        if est is not None:
            self._keep(est)
            self._seen(est, d.t)
        return rest, est

    def _seen(self, est: Estimate, t: float) -> None:
        if est.sigma_trajectories is not None and est.sigma is not None:
            self.seen = SeenSigma(t, est.sigma_trajectories, est.sigma.wm, est.sigma.wc)

    def _expected_latency(self) -> float:
        """[s] how late after its observation this step's control is expected to reach the robot:
        the median of the last five steps' (0 without `lead`, or before there were any)."""
        return float(np.median(self.latencies)) if self.lead and self.latencies else 0.0

    def _outside_paths(self) -> np.ndarray | None:
        """(K, N, 4) the vehicles out of the game at constant velocity from the plan's start."""
        return None if self.outside is None else constant_velocity_predictions(self.outside, self.spec.n_knots,
                                                                               self.spec.dt)

    def _minimal_risk(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The minimal-risk manoeuvre from x (M, 4), seeing the vehicles out of the game too."""
        if self.outside is None or len(x) < self.spec.n_players:
            return minimal_risk(self.spec, x)
        radii = np.array(list(self.spec.radii) + [max(self.spec.radii)] * len(self.outside))
        return minimal_risk(self.spec, np.vstack([x, self.outside]), radii)

    def _moved_on(self, x: np.ndarray, seconds: float) -> np.ndarray:
        """x (M, 4) `seconds` on: the robot under the control it applies, the others straight on."""
        U = np.zeros((len(x), 2))
        U[0] = self.applied
        return dynamics.step(x, U, seconds)

    def _context(self, x: np.ndarray, x_plan: np.ndarray, step: int, t: float, gap: float | None, ahead,
                 rest: str | None) -> StepContext:
        return StepContext(spec=self.plan_spec, x=x, x_plan=x_plan, step=step, t=t, gap=gap, prev_x=self.prev_x, belief=self.belief,
                           warm=self.warm, plan_theta=self.plan_theta(), robot_theta=self.robot_theta,
                           solver=self.solver, reselection=self.reselection, ahead=ahead, estimator=self.est,
                           games=self.games, clock=self.clock, rest=rest, seen=self.seen, x_var=self.x_var,
                           steps_planned=self.steps_planned)

    def _keep(self, est: Estimate) -> None:
        """What an estimate changed: the belief and the sigma-point games' warm starts."""
        if est.belief is not None:
            self.belief = est.belief
        if est.sigma_warm is not None:
            self.warm = replace(self.warm, sigma=est.sigma_warm)

    def _knots_since(self, t: float) -> float:
        """The time since the previous observation in knots: a whole number when it is one to
        round-off (a source at the knot period), else the fraction."""
        g = (t - self.prev_t) / self.spec.dt
        return float(round(g)) if abs(g - round(g)) < 1e-6 else g

    def _bridge(self, gap: float | None) -> None:
        """Missed observations: the previous plan was shifted for one knot only; and past what
        the estimator measures across, a time update, and from here on as at the first step."""
        more = 0 if gap is None else min(int(round(gap)) - 1, self.spec.n_knots - 2)
        w = self.warm
        if more > 0 and w.plan is not None:
            duals = None if w.plan_duals is None else shift_duals(*w.plan_duals, self.spec.n_knots, more)
            self.warm = w.with_plan(dynamics.shift_plan(*w.plan, self.spec.dt, more), duals)
        if self.estimates and gap is not None and not self.est.bridges(gap):
            self.behind = None  # nothing measured before the silence still applies
            self.belief = self.est.time_update(self.belief, gap)
            self.last = replace(self.last, x=None)
            self.warm = replace(self.warm, sigma=None)

    def _control(self, x: np.ndarray, t: float, sol: Plan, hold: float) -> tuple[np.ndarray, np.ndarray, bool, str]:
        """(the robot's control (2,), its planned states (N, 4), whether the stuck fallback gave
        them, why the control is not this plan's: see StepOutput.fallback), and the next step's
        warm start of the plan, for the plan's start x (M, 4) at time t [s], the control held
        `hold` [s]. Only a plan that converged and passes `check_plan` steers."""
        self.unsolved = 0 if sol.solved else self.unsolved + 1
        stuck = None
        # past the plan deadline there is no time for another solve
        if (self.stuck_steps and self.unsolved >= self.stuck_steps and self.method != "constant-velocity"
                and not self.clock.out_of_time()):
            stuck, _ = plan_constant_velocity(self.plan_spec, x, self.robot_theta, None,
                                              self.clock.local_options(self.solver))
            stuck = stuck if stuck.solved and check_plan(self.spec, x, stuck.X, stuck.U, self._outside_paths()) is None \
                else None
        if stuck is not None:
            # the joint game starts afresh next step: its last start did not converge
            self.warm = self.warm.with_plan(None, None)
            self.steering = TimedPlan(t, stuck.X[0], stuck.U[0], self.spec.dt)
            return self.steering.control_over(t, hold), stuck.X[0], True, ""
        why = (f"this step's plan is {sol.status}" if not sol.solved else
               check_plan(self.spec, x, sol.X, sol.U, self._outside_paths()))
        # an unconverged plan from this state is still the better warm start, unless it is far off
        if sol.solved or np.all(np.isfinite(sol.U)) and sol.max_violation < PLAN_VIOLATION_LIMIT:
            self.warm = self.warm.with_plan(dynamics.shift_plan(sol.X, sol.U, self.spec.dt),
                                            self.games.shifted_duals(sol))
        elif self.warm.plan is not None:
            self.warm = self.warm.with_plan(dynamics.shift_plan(*self.warm.plan, self.spec.dt), None)
        if why is None:
            self.steering = TimedPlan(t, sol.X[0], sol.U[0], self.spec.dt)
            return self.steering.control_over(t, hold), sol.X[0], False, ""
        return self._read_plan(x, t, why, hold)

    def interim_control(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, str]:
        """(control (2,), planned states (N, 4), fallback) for an observation that gets no step of
        its own (a newer one queued behind it): the newest checked plan read at its time while it
        is fresh, else the minimal-risk manoeuvre from its state. Changes nothing of the core's."""
        x = self.tracker.peek(obs)
        if x.shape != (self.spec.n_players, 4) or not np.all(np.isfinite(x)):
            raise ValueError(f"observation: x has shape {x.shape}, expected {(self.spec.n_players, 4)}, all known")
        return self.interim_for(x, float(obs.t))

    def interim_for(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, str]:
        """`interim_control` from the joint state x (M, 4) at time t [s]; M may be 1 (the robot
        alone: the car-ahead check of the minimal-risk manoeuvre then has nobody to look at)."""
        hold = self.spec.dt if self.prev_t is None or not t > self.prev_t else t - self.prev_t
        u, X, _, why = self._read_plan(x, t, "a newer observation came before its step", hold)
        return u, X, why

    def _read_plan(self, x: np.ndarray, t: float, why: str, hold: float) -> tuple[np.ndarray, np.ndarray, bool, str]:
        """The newest checked plan, read at time t, while it is fresh; else the minimal-risk
        manoeuvre. Never a plan past its horizon or its freshness."""
        p = self.steering
        u, finishing, braking = read_on(self.spec, p, t, hold, x)
        finishing = " (finishing its manoeuvre: braking now would leave the road)" if finishing else ""
        if u is not None:
            k = int(np.floor((t - p.t0) / p.dt + 1e-9))
            rest = np.concatenate([p.X[k:], np.repeat(p.X[-1:], k, 0)])  # its states from now on
            return u, rest, False, f"previous plan, {t - p.t0:.2f} s old{finishing}: {why}"
        u, X = braking or self._minimal_risk(x)
        return u, X, False, f"minimal-risk: {why}" + ("" if p is None else f"; no checked plan since {t - p.t0:.2f} s")

    def _solve_next_ahead(self, x: np.ndarray, step: int) -> None:
        """The next step's sigma-point games, started now from this state and belief, for an
        observation the last gap on."""
        self.ahead.drop()
        gap = self.clock.last_gap
        try:
            # the pool is still on an earlier step's games: the estimator skips steps, no batch queues up
            if self.ahead.enabled and self.behind is None and self.est.bridges(gap):
                w = self.warm.sigma
                b = self.est.batch(self.belief, x, step + 1, None if w is None else list(w.starts),
                                   None if w is None else w.points, gap, robot_theta=self.robot_theta)
                self.ahead.start(b, self.games, self.clock)
        except Exception as exc:  # this step is done: the next one builds its batch itself
            log.warning("the next step's games could not be started ahead: %s: %s", type(exc).__name__, exc)

    def _output(self, obs: Observation, u, plan, stuck: bool, planned: Planned, est: Estimate, step_time_s: float,
                control_s: float) -> StepOutput:
        sigma_weights = None if est.sigma is None else est.sigma.wm
        return StepOutput(step=obs.step, t=obs.t, u=u, plan=plan.copy(), prediction=planned.prediction,
            belief=self.belief if self.strategy.reports_belief else None, ellipses=planned.ellipses,
            sigma_trajectories=est.sigma_trajectories, step_time_s=step_time_s,
            games=est.games + (est.planned is None), redispatched=est.redispatched, failed=est.failed,
            plan_status=planned.plan.status, robust_fallback=planned.robust_fallback, stuck_fallback=stuck,
            reselected=est.reselected, update=est.update, inflated=est.inflated, late=est.late, unsolved=est.unsolved,
            nis=est.nis, information=est.information, control_latency_s=control_s, sigma_weights=sigma_weights)
