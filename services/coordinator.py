"""The coordinator's core: each observation in, the robot's control and the prediction out.

A step checks the observation, bridges missed ones, then lets its method (`services.methods`)
estimate and plan, and chooses the control: the plan's first one, or a fallback when there is
no plan to follow. The Zenoh service around it is `services.coordinator_service`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import GameJob, Observation
from lucidgames.protocol.solution import SolveStatus, SolverOptions
from lucidgames.workers import dynamics
from lucidgames.workers.potential import shift_duals

from .batch import MIN_BUDGET_S
from .dispatch import BatchReport, Deadline, merge_reports
from .estimator import Belief, EstimatorOptions, Estimator, SigmaBatch
from .methods import METHODS as _STRATEGIES, Estimate, Plan, Planned
from .pending import PendingBatch
from .planner import Ellipses, plan_constant_velocity

log = logging.getLogger(__name__)
METHODS = tuple(_STRATEGIES)
# Games in the loop are warm-started every 0.15 s and need their predictions only to well
# within the measurement noise (0.05 m): one or two SQP iterations a game instead of four or
# five (a real-time-iteration regime), and a game unsolved after 20 is handled as a failed one
# rather than stalling its batch. Half the pair curvature keeps the QPs convex far more often.
LOOP_SOLVER = SolverOptions(tol_stationarity=2e-2, tol_feasibility=1e-3, tol_complementarity=1e-4,
                            max_iterations=20, qp_tolerance=1e-6, pair_curvature=0.5)
# Every this many steps, over the first RESELECT_UNTIL, the plan's game is also solved from a
# cold start and the equilibrium of lower potential kept (0: never): a plan warm-started step
# after step stays on the equilibrium the prior's first steps chose (docs/design.md)
RESELECT_STEPS = 5
RESELECT_UNTIL = 40
PLAN_VIOLATION_LIMIT = 0.1  # [m] largest violation of a non-converged plan still followed
# An observation may move the scene on by at most this much; a larger jump would become the
# baseline every later observation is measured against (send `reset` to start anew instead)
MAX_STEP_JUMP = 10_000
MAX_TIME_JUMP_S = 600.0  # [s]
FAR_OFF_ROAD_M = 50.0  # [m] a state this far beyond the road's edges is no observation of this scene
# After this many steps in a row without a converged plan the robot plans alone around the
# others' constant-velocity predictions (0: never): two cars side by side where the road
# narrows, each yielding to the other in its own game, otherwise brake side by side
STUCK_STEPS = 2
# of a step's deadline: the games must be in by GAMES_SHARE of it, the local plan solves end by
# PLAN_SHARE; the rest is for publishing
GAMES_SHARE = 0.8
PLAN_SHARE = 0.95
BatchSolver = Callable[[list[GameJob]], BatchReport]
# from the first observation x (M, 4) and the parameter space: the robot's objective (3,) and
# the prior belief (a scene file's, which may take both from what it first sees)
Initial = Callable[[np.ndarray, object], tuple[np.ndarray, Belief]]


@dataclass(frozen=True)
class StepOutput:
    step: int
    t: float
    u: np.ndarray  # (2,) robot control to apply [rad/s, m/s^2]
    plan: np.ndarray  # (N, 4) robot's planned states
    prediction: np.ndarray  # (M, N, 4) predicted joint trajectory (agents' rows are the prediction)
    belief: Belief | None
    ellipses: Ellipses | None
    sigma_trajectories: np.ndarray | None  # (S, M, N, 4) from the current state
    step_time_s: float
    games: int
    redispatched: int
    failed: int
    plan_status: str
    robust_fallback: bool
    stuck_fallback: bool = False  # the control came from the constant-velocity plan (STUCK_STEPS)
    # the plan is the cold start's equilibrium, of lower potential, and another one than the
    # warm start's (a car's position somewhere more than a radius apart; RESELECT_STEPS)
    reselected: bool = False
    update: str = ""  # the measurement update: "done", or why there was none
    inflated: tuple[int, ...] = ()  # agents whose covariance the innovation gate widened
    in_game: tuple[str, ...] = ()  # tracked vehicles: the ids of the game's rows
    out_of_game: tuple[tuple[str, str], ...] = ()  # tracked vehicles left out: (id, why)
    others: tuple[tuple[str, ...], np.ndarray] | None = None  # (ids (K,), constant-velocity X (K, N, 4))
    late: int = 0  # games that missed the step's deadline (failed, the estimator's policy took over)
    # tracked vehicles with a mixture prediction: the weights (M, H) of services.hypotheses'
    # HYPOTHESES behind each row of `prediction` (the robot's row NaN)
    weights: np.ndarray | None = None
    sigma_weights: np.ndarray | None = None  # (S,) the UKF mean weights of sigma_trajectories
    control_latency_s: float = 0.0  # [s] from the observation's arrival to the control


def _stopped_in_time(r) -> bool:
    return (r.status == SolveStatus.TIME_LIMIT.value and r.X is not None and r.U is not None
            and bool(np.all(np.isfinite(r.X)) and np.all(np.isfinite(r.U))))


class CoordinatorCore:
    """Consumes observations in order; `solve_batch` sends a list of games to the pool."""

    def __init__(self, spec: GameSpec, robot_theta: np.ndarray, method: str, solve_batch: BatchSolver,
                 theta_true: np.ndarray | None = None, estimator: EstimatorOptions = EstimatorOptions(),
                 solver: SolverOptions = LOOP_SOLVER, stuck_steps: int = STUCK_STEPS,
                 reselect_steps: int = RESELECT_STEPS, initial: Initial | None = None,
                 deadline_s: float | None = None, pipeline: bool = False):
        if method not in METHODS:
            raise ValueError(f"method: unknown {method!r}; choose one of {list(METHODS)}")
        if method == "oracle" and theta_true is None:
            raise ValueError("method oracle needs the true parameters")
        for name, v in (("stuck_steps", stuck_steps), ("reselect_steps", reselect_steps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: need an integer >= 0, got {v!r}")
        self._args = dict(spec=spec, robot_theta=robot_theta, method=method, solve_batch=solve_batch,
                          theta_true=theta_true, estimator=estimator, solver=solver, stuck_steps=stuck_steps,
                          reselect_steps=reselect_steps, initial=initial, deadline_s=deadline_s, pipeline=pipeline)
        self.spec, self.method, self.solve_batch, self.solver = spec, method, solve_batch, solver
        self.strategy = _STRATEGIES[method]
        self.robot_theta = np.asarray(robot_theta, float)
        self.est = Estimator(spec, self.robot_theta, estimator, solver)
        self.belief = self.est.space.prior()
        self.theta_true = None if theta_true is None else np.asarray(theta_true, float)
        self.stuck_steps, self.reselect_steps = stuck_steps, reselect_steps
        self.prev_x: np.ndarray | None = None
        self.prev_step = -1
        self.prev_t: float | None = None
        self.plan_warm: tuple[np.ndarray, np.ndarray] | None = None
        self.plan_duals: tuple[np.ndarray, np.ndarray] | None = None
        self.sigma_warm: list | None = None
        self.sigma_points: np.ndarray | None = None  # (S, q) the parameters sigma_warm was solved for
        self.steps_planned = 0  # steps this coordinator has answered
        self.unsolved = 0  # steps in a row without a converged plan
        self.initial = initial
        if deadline_s is not None and not (np.isfinite(deadline_s) and deadline_s > 0):
            raise ValueError(f"deadline_s: need a positive time [s] or None, got {deadline_s!r}")
        self.deadline_s = deadline_s
        self._step_deadline: float | None = None  # monotonic [s] by which this step's games must be in
        self._plan_deadline: float | None = None  # and by which its local plan solves must end
        # the next step's sigma-point games solved ahead (services.pending), with a solve_batch
        # that may be called from two threads at once (a dispatcher)
        self.pipeline = bool(pipeline)
        self._pending: PendingBatch | None = None
        self.steps_ahead = 0  # steps whose batch was solved ahead
        self._last_gap = 1.0  # knots between the last two observations: the next gap expected
        self._received: float | None = None  # when the last observation arrived (monotonic [s])
        self._interval: float | None = None  # [s] between the last two arrivals: the next one expected

    @property
    def estimates(self) -> bool:
        return self.strategy.estimates

    @property
    def players(self) -> int:
        """The rows an observation must have."""
        return self.spec.n_players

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

    def reselect_due(self) -> bool:
        n = self.steps_planned
        return (bool(self.reselect_steps) and self.plan_warm is not None and 0 < n <= RESELECT_UNTIL
                and n % self.reselect_steps == 0)

    def plan_theta(self) -> np.ndarray:
        """(M, 3) the parameters the plan's game is solved at."""
        if self.method == "oracle":
            return self.theta_true
        return self.est.space.theta(self.belief.mean, self.robot_theta)

    def run_batch(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
                  cold: tuple[GameJob, ...] = ()) -> BatchReport:
        """Solve a sigma-point batch with `extra` and `cold` games riding along, and keep each
        sigma game's solution, shifted, as the next step's warm start."""
        rep, warm = self.solve_sigma(b, extra, shift, cold, self._step_deadline)
        self.keep_warm(b, warm)
        return rep

    def keep_warm(self, b: SigmaBatch, warm: list) -> None:
        self.sigma_warm = warm
        self.sigma_points = b.sigma.points

    def finish_pending(self, p: PendingBatch) -> BatchReport:
        """The batch solved ahead, once it is in, its solutions kept as the next warm starts."""
        rep, warm = p.result()
        self.keep_warm(p.batch, warm)
        return rep

    def solve_sigma(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
                    cold: tuple[GameJob, ...] = (), deadline: float | None = None,
                    on_central=None) -> tuple[BatchReport, list]:
        """(the batch's report, each sigma game's solution shifted as a warm start or None),
        changing nothing of the core's: a pending batch runs this in a thread of its own."""
        # shift: steps from this batch's state to the next one's (a first batch at the current
        # state is followed by one from the same state)
        k = int(round(b.gap)) if shift is None else shift
        if b.central_first:
            rep = self._central_first(b, extra, cold, k, deadline, on_central)
        else:
            rep = self._solve(list(b.jobs) + list(extra) + list(cold), deadline)
        res = [rep.results.get(j.id) for j in b.jobs]
        # a game stopped at its budget is no measurement, but where it got to is a better
        # start for the next step's game than a cold one
        done = [i for i, r in enumerate(res) if r is not None and (r.solved or _stopped_in_time(r))]
        warm: list = [None] * len(res)  # per sigma index; a failed one starts cold next step
        if done:
            # one shift for all the plans (the dynamics broadcast over leading axes)
            Xs, Us = dynamics.shift_plan(np.stack([res[i].X for i in done]), np.stack([res[i].U for i in done]),
                                         self.spec.dt, k)
            for n, i in enumerate(done):
                warm[i] = ((Xs[n], Us[n]), self._shifted_duals(res[i], k))
        return rep, warm

    def _central_first(self, b: SigmaBatch, extra, cold, k: int, deadline, on_central) -> BatchReport:
        """After a large update no earlier game is near the new sigma points, but the central
        game, solved first, is: the others then start warm from it (about half the work)."""
        first = self._solve([b.jobs[0]], deadline)
        r0 = first.results.get(b.jobs[0].id)
        if on_central is not None:
            on_central(r0)
        if r0 is not None and r0.solved:
            b = b.rewarm(r0)
            extra = tuple(self.from_central(j, r0, k) for j in extra)
        return merge_reports(first, self._solve(list(b.jobs[1:]) + list(extra) + list(cold), deadline))

    def from_central(self, job: GameJob, r0, k: int) -> GameJob:
        """The plan's job warm-started from the central game's solution, `k` knots on: it was
        solved at the plan's parameters, from the state before."""
        return replace(job, warm_start=dynamics.shift_plan(r0.X, r0.U, self.spec.dt, k),
                       warm_duals=self._shifted_duals(r0, k))

    def _solve(self, jobs: list[GameJob], deadline: float | None, urgent: bool = False) -> BatchReport:
        kw = {} if deadline is None else {"deadline": deadline}
        if urgent:
            kw["urgent"] = True
        return self.solve_batch(jobs, **kw)

    def solve_plan(self, jobs: list[GameJob]) -> BatchReport:
        """The plan's games, urgent: the workers serve them before a pending batch's."""
        return self._solve(jobs, self._step_deadline, urgent=True)

    def take_pending(self, gap: float | None) -> PendingBatch | None:
        """The batch solved ahead for this observation, if it was started from the previous
        state for this gap; a batch for another is dropped (its answers come to nobody)."""
        p, self._pending = self._pending, None
        if p is None or gap is None or gap != p.gap or self.prev_x is None or not np.array_equal(p.x_prev, self.prev_x):
            return None
        if p.deadline is not None:
            # now it is known: as for a batch sent at this observation, but never less time than
            # that from the batch's own start (an observation that queued behind the step before)
            p.deadline.move(max(self._step_deadline, p.started + GAMES_SHARE * self.deadline_s))
        self.steps_ahead += 1
        return p

    def _start_pending(self, x: np.ndarray, step: int, gap: float) -> None:
        """The next step's sigma-point games, started now from this state and belief, for an
        observation `gap` knots on (the last gap again)."""
        self._pending = None
        if not (self.pipeline and self.strategy.pipelines and self.estimates and self.est.bridges(gap)):
            return
        b = self.est.batch(self.belief, x, step + 1, self.sigma_warm, self.sigma_points, gap)
        deadline = None
        if self.deadline_s is not None:
            # the batch's games are due GAMES_SHARE of a deadline after the observation they are
            # for; until it comes, after the one expected (moved when it comes: take_pending)
            now = time.monotonic()
            expected = now if self._interval is None else max(now, self._received + self._interval)
            deadline = Deadline(expected + GAMES_SHARE * self.deadline_s)
        self._pending = PendingBatch(b, gap, lambda on_central: self.solve_sigma(b, deadline=deadline,
                                                                                 on_central=on_central),
                                     deadline)

    def local_options(self) -> SolverOptions:
        """The solver options of a plan solved here: with a deadline, a budget that ends by
        PLAN_SHARE of it (the SQP stops there with status time_limit)."""
        if self._plan_deadline is None:
            return self.solver
        left = max(MIN_BUDGET_S, self._plan_deadline - time.monotonic())
        return self.solver if left >= self.solver.time_limit_s else replace(self.solver, time_limit_s=left)

    def out_of_time(self) -> bool:
        """Whether this step's plan deadline has passed (never without a deadline)."""
        return self._plan_deadline is not None and time.monotonic() >= self._plan_deadline

    def _shifted_duals(self, r, k: int = 1):
        if r.dual_dynamics is None:
            return None
        return shift_duals(r.dual_dynamics, r.dual_inequality, self.spec.n_knots, k)

    def step(self, obs: Observation, on_control: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
             received: float | None = None) -> StepOutput:
        """One observation's step. `on_control(step, u (2,), plan (N, 4))` hears of the control
        as soon as it is chosen (with a pending batch, before the measurement update);
        `received` (time.monotonic() [s]) is when the observation came, the start of its
        deadline and of the control's latency (default: now)."""
        t0 = time.perf_counter()
        start = time.monotonic()
        received = start if received is None else min(received, start)
        if self._received is not None:
            self._interval = received - self._received
        self._received = received
        # the games of this step must be in by then; the planning after them takes the rest
        self._step_deadline = None if self.deadline_s is None else received + GAMES_SHARE * self.deadline_s
        self._plan_deadline = None if self.deadline_s is None else received + PLAN_SHARE * self.deadline_s
        x = self._checked(obs)
        if self.initial is not None and self.prev_step < 0:
            self.robot_theta, self.belief = self.initial(x, self.est.space)
            self.est.robot_theta = self.robot_theta
        plan_mean = self.belief.mean.copy() if self.estimates else None  # the plan's parameters
        gap = None if self.prev_x is None else self._knots_since(obs.t)
        self._bridge(gap)
        est: Estimate = self.strategy.estimate(self, x, obs.step, gap)
        planned: Planned = self.strategy.plan(self, x, est)
        sol = planned.plan
        u, plan, stuck = self._control(x, sol)
        control_s = time.monotonic() - received
        if on_control is not None:
            on_control(obs.step, u, plan)
        if est.pending is not None:
            est = self.strategy.measure(self, est, x)
        self.strategy.after_plan(self, sol, plan_mean, est)
        self.prev_x, self.prev_step, self.prev_t = x, obs.step, float(obs.t)
        self.steps_planned += 1
        if gap is not None:
            self._last_gap = gap
        try:
            self._start_pending(x, obs.step, self._last_gap)
        except Exception as exc:  # this step is done: the next one builds its batch itself
            log.warning("the next step's games could not be started ahead: %s: %s", type(exc).__name__, exc)
        return StepOutput(obs.step, obs.t, u, plan.copy(), planned.prediction,
                          self.belief if self.strategy.reports_belief else None, planned.ellipses,
                          est.sigma_trajectories, time.perf_counter() - t0,
                          est.games + (est.planned is None), est.redispatched, est.failed, sol.status,
                          planned.robust_fallback, stuck, est.reselected, est.update, est.inflated, late=est.late,
                          sigma_weights=None if est.sigma is None else est.sigma.wm, control_latency_s=control_s)

    def _checked(self, obs: Observation) -> np.ndarray:
        x = np.asarray(obs.x, float)
        if x.shape != (self.spec.n_players, 4):
            raise ValueError(f"observation: x has shape {x.shape}, expected {(self.spec.n_players, 4)}")
        check_advance(obs, self.prev_step, self.prev_t)
        check_plausible(self.spec, x, None if self.prev_x is None else self.prev_x,
                        None if self.prev_t is None else obs.t - self.prev_t)
        return x

    def _knots_since(self, t: float) -> float:
        """The time since the previous observation in knots: a whole number when it is one to
        round-off (a source at the knot period), else the fraction."""
        g = (t - self.prev_t) / self.spec.dt
        return float(round(g)) if abs(g - round(g)) < 1e-6 else g

    def _bridge(self, gap: float | None) -> None:
        """Missed observations: the previous plan was shifted for one knot only; and past what
        the estimator measures across, a time update, and from here on as at the first step."""
        more = 0 if gap is None else min(int(round(gap)) - 1, self.spec.n_knots - 2)
        if more > 0 and self.plan_warm is not None:
            self.plan_warm = dynamics.shift_plan(*self.plan_warm, self.spec.dt, more)
            if self.plan_duals is not None:
                self.plan_duals = shift_duals(*self.plan_duals, self.spec.n_knots, more)
        if self.estimates and gap is not None and not self.est.bridges(gap):
            self.belief = self.est.time_update(self.belief, gap)
            self.prev_x, self.sigma_warm, self.sigma_points = None, None, None

    def _control(self, x: np.ndarray, sol: Plan) -> tuple[np.ndarray, np.ndarray, bool]:
        """(the robot's control (2,), its planned states (N, 4), whether the stuck fallback
        gave them), and the next step's warm start of the plan."""
        self.unsolved = 0 if sol.solved else self.unsolved + 1
        stuck = None
        # past the plan deadline there is no time for another solve: the plan at hand is followed
        if (self.stuck_steps and self.unsolved >= self.stuck_steps and self.method != "constant-velocity"
                and not self.out_of_time()):
            stuck, _ = plan_constant_velocity(self.spec, x, self.robot_theta, None, self.local_options())
            stuck = stuck if stuck.solved else None
        if stuck is not None:
            # the joint game starts afresh next step: its last start did not converge
            self.plan_warm = self.plan_duals = None
            return stuck.U[0, 0].copy(), stuck.X[0], True
        plan = sol.X[0]
        # an unconverged plan from this state still beats an old one, unless it is far off
        if sol.solved or np.all(np.isfinite(sol.U)) and sol.max_violation < PLAN_VIOLATION_LIMIT:
            u = sol.U[0, 0].copy()
            self.plan_warm = dynamics.shift_plan(sol.X, sol.U, self.spec.dt)
            self.plan_duals = self._shifted_duals(sol)
        elif self.plan_warm is not None:
            u = self.plan_warm[1][0, 0].copy()  # keep following the previous plan
            self.plan_warm = dynamics.shift_plan(*self.plan_warm, self.spec.dt)
            self.plan_duals = None
        else:
            u = np.array([0.0, -1.0])  # no plan at all: straight, gentle braking
        return u, plan, False


def check_advance(obs: Observation, prev_step: int, prev_t: float | None) -> None:
    """Refuse an observation whose step or time does not advance from the previous one's
    (prev_step -1 and prev_t None before the first), or moves the scene on by more than a
    scene can move."""
    if obs.step <= prev_step:
        raise ValueError(f"observation: step {obs.step} is not after {prev_step}")
    if prev_t is None:
        return
    if not obs.t > prev_t:
        raise ValueError(f"observation: t {obs.t} s is not after the previous observation's {prev_t} s")
    steps, seconds = obs.step - prev_step, obs.t - prev_t
    if steps > MAX_STEP_JUMP or seconds > MAX_TIME_JUMP_S:
        raise ValueError(f"observation: a jump of {steps} steps and {seconds:.4g} s is more than "
                         f"{MAX_STEP_JUMP} steps or {MAX_TIME_JUMP_S:g} s; send reset to start the scene anew")


def implausible(spec: GameSpec, x: np.ndarray, prev: np.ndarray | None, seconds: float | None) -> list[str]:
    """Why each row of x (M, 4) cannot be a vehicle of this scene, if it cannot: a speed past
    twice the speed bound, a place far off the road, or a move from its previous state (M, 4)
    faster than that in the time since."""
    road, vmax = spec.road, 2.0 * spec.bounds.speed_max
    out = []
    for i, s in enumerate(x):
        why = None
        if not -1.0 <= s[3] <= vmax:
            why = f"speed {s[3]:.4g} m/s outside [-1, {vmax:g}]"
        elif not road.lowest() - FAR_OFF_ROAD_M <= s[1] <= road.y_max + FAR_OFF_ROAD_M:
            why = f"y {s[1]:.4g} m is more than {FAR_OFF_ROAD_M:g} m off the road"
        elif prev is not None and seconds is not None and np.linalg.norm(s[:2] - prev[i, :2]) > vmax * seconds + 5.0:
            why = f"moved {np.linalg.norm(s[:2] - prev[i, :2]):.4g} m in {seconds:.4g} s"
        out.append(why)
    return out


def check_plausible(spec: GameSpec, x: np.ndarray, prev: np.ndarray | None, seconds: float | None) -> None:
    bad = [(i, why) for i, why in enumerate(implausible(spec, x, prev, seconds)) if why]
    if bad:
        raise ValueError("observation: implausible state(s): " + "; ".join(f"row {i}: {w}" for i, w in bad))
