"""The coordinator: estimator and planner each step, as a pure core and a Zenoh service.

Methods (`--method`):
- `lucidgames`: UKF estimate of the agents' parameters, game at the belief mean;
- `robust`: the same, with safety ellipses around the sigma-point predictions;
- `oracle`: the game with the agents' true parameters;
- `prior`: the game with the belief frozen at the prior;
- `constant-velocity`: agents on straight constant-speed lines, the robot plans around them.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError, pack
from lucidgames.protocol.messages import (
    Control, GameJob, GameResult, Observation, belief_map, decode_observation, encode_control, encode_error, encode_prediction,
)
from lucidgames.protocol.session import direct_callback
from lucidgames.workers import dynamics
from lucidgames.protocol.game import GameProblem, GameSpec
from lucidgames.workers.potential import shift_duals
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.sqp import solve_game

from .dispatch import BatchReport, merge_reports
from .estimator import Belief, Estimator, EstimatorOptions, EstimatorStep, SigmaBatch
from .planner import (Ellipses, braking_start, braking_stays_on_road, plan_constant_velocity, robust_keep_out,
                      shift_trajectories)

METHODS = ("lucidgames", "robust", "oracle", "prior", "constant-velocity")
# Games in the loop are warm-started every 0.15 s and only need their predictions to well
# within the measurement noise (0.05 m): relative stationarity 2e-2, feasibility 1e-3 [m]
# and complementarity 1e-4 take one or two SQP iterations per warm solve instead of four to
# five (a real-time-iteration regime; the estimates were measured unchanged). A game still
# unsolved after 20 iterations would stall its whole batch: it is reported as not solved
# and handled by the estimator's policy instead. QPs solved to 1e-6 rather than 1e-8 save
# interior-point iterations and lose nothing at these tolerances. With half of the concave
# curvature of the pair terms Clarabel fails on 1 QP in 40 instead of 1 in 7 (each failure
# costs a fallback QP): 10-25 % less solve time at these tolerances. With none of it the QPs
# fail even less but convergence is linear and slower; the tight default keeps all of it.
LOOP_SOLVER = SolverOptions(tol_stationarity=2e-2, tol_feasibility=1e-3, tol_complementarity=1e-4,
                            max_iterations=20, qp_tolerance=1e-6, pair_curvature=0.5)
# Every this many steps the plan's game is also solved from a cold start, and the equilibrium
# of lower potential is kept (0: never). A plan warm-started step after step stays on the
# equilibrium its first, prior-driven steps chose (who yields to whom), after the estimates
# have converged to parameters whose fresh equilibrium is another
RESELECT_STEPS = 5
# ... over the first this many steps: the lineage to leave is the one the prior drove; later
# the two starts found the same equilibrium (in 48 runs of overtaking and merging, 3 players,
# reselection took another one 12 times, all within the first 40 steps)
RESELECT_UNTIL = 40
PLAN_VIOLATION_LIMIT = 0.1  # [m] largest violation of a non-converged plan still followed
# After this many steps in a row without a converged plan the robot plans alone around the
# others' constant-velocity predictions (0: never). A game with no plan is mostly two cars
# side by side where the road narrows, each braking to let the other in: the game at the
# belief mean has the robot yield while the driver's own game has the driver yield, and
# following the last plans kept the robot braking beside it into a collision (obstacle seed
# 39 of the study); planned around where the others are heading now, it goes on instead.
STUCK_STEPS = 2
BatchSolver = Callable[[list[GameJob]], BatchReport]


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


class CoordinatorCore:
    """Consumes observations in order; `solve_batch` sends a list of games to the pool."""

    def __init__(self, spec: GameSpec, robot_theta: np.ndarray, method: str, solve_batch: BatchSolver,
                 theta_true: np.ndarray | None = None, estimator: EstimatorOptions = EstimatorOptions(),
                 solver: SolverOptions = LOOP_SOLVER, stuck_steps: int = STUCK_STEPS,
                 reselect_steps: int = RESELECT_STEPS):
        if method not in METHODS:
            raise ValueError(f"method: unknown {method!r}; choose one of {list(METHODS)}")
        if method == "oracle" and theta_true is None:
            raise ValueError("method oracle needs the true parameters")
        self.spec, self.method, self.solve_batch, self.solver = spec, method, solve_batch, solver
        self.robot_theta = np.asarray(robot_theta, float)
        self.est = Estimator(spec, self.robot_theta, estimator, solver)
        self.belief = self.est.space.prior()
        self.theta_true = None if theta_true is None else np.asarray(theta_true, float)
        self.prev_x: np.ndarray | None = None
        self.prev_step = -1
        self.plan_warm: tuple[np.ndarray, np.ndarray] | None = None
        self.plan_duals: tuple[np.ndarray, np.ndarray] | None = None
        self.sigma_warm: list | None = None
        self.sigma_points: np.ndarray | None = None  # (S, q) the parameters sigma_warm was solved for
        if isinstance(stuck_steps, bool) or not isinstance(stuck_steps, int) or stuck_steps < 0:
            raise ValueError(f"stuck_steps: need an integer >= 0, got {stuck_steps!r}")
        self.stuck_steps = stuck_steps
        if isinstance(reselect_steps, bool) or not isinstance(reselect_steps, int) or reselect_steps < 0:
            raise ValueError(f"reselect_steps: need an integer >= 0, got {reselect_steps!r}")
        self.reselect_steps = reselect_steps
        self.steps_planned = 0  # steps this coordinator has answered
        self.unsolved = 0  # steps in a row without a converged plan

    def _reselect(self) -> bool:
        n = self.steps_planned
        return (bool(self.reselect_steps) and self.plan_warm is not None and 0 < n <= RESELECT_UNTIL
                and n % self.reselect_steps == 0)

    @property
    def estimates(self) -> bool:
        return self.method in ("lucidgames", "robust")

    def _theta_for_plan(self) -> np.ndarray:
        if self.method == "oracle":
            return self.theta_true
        return self.est.space.theta(self.belief.mean, self.robot_theta)

    def _run_batch(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
                   cold: tuple[GameJob, ...] = ()):
        # the next batch's games start at the state this one is measured against (shift:
        # steps from this batch's state to the next one's; a first batch at the current
        # state is followed by one from the same state)
        k = b.gap if shift is None else shift
        if b.central_first:
            # after a large update no earlier game is near the new sigma points, but the
            # central game, solved first, is: the others then start warm (about half the work)
            first = self.solve_batch([b.jobs[0]])
            r0 = first.results.get(b.jobs[0].id)
            if r0 is not None and r0.solved:
                b = b.rewarm(r0)
                # the plan rides along at the mean the central game was solved for, one step on
                duals = (None if r0.dual_dynamics is None
                         else shift_duals(r0.dual_dynamics, r0.dual_inequality, self.spec.n_knots, k))
                extra = tuple(replace(j, warm_start=dynamics.shift_plan(r0.X, r0.U, self.spec.dt, k), warm_duals=duals)
                              for j in extra)
            rep = merge_reports(first, self.solve_batch(list(b.jobs[1:]) + list(extra) + list(cold)))
        else:
            rep = self.solve_batch(list(b.jobs) + list(extra) + list(cold))
        res = [rep.results.get(j.id) for j in b.jobs]
        done = [i for i, r in enumerate(res) if r is not None and r.solved]
        warm: list = [None] * len(res)  # per sigma index; a failed one starts cold next step
        if done:
            # one shift for all the plans (the dynamics broadcast over leading axes)
            Xs, Us = dynamics.shift_plan(np.stack([res[i].X for i in done]), np.stack([res[i].U for i in done]),
                                         self.spec.dt, k)
            for n, i in enumerate(done):
                r = res[i]
                duals = (None if r.dual_dynamics is None
                         else shift_duals(r.dual_dynamics, r.dual_inequality, self.spec.n_knots, k))
                warm[i] = ((Xs[n], Us[n]), duals)
        self.sigma_warm = warm
        self.sigma_points = b.sigma.points
        return rep

    def step(self, obs: Observation) -> StepOutput:
        t0 = time.perf_counter()
        x = np.asarray(obs.x, float)
        if x.shape != (self.spec.n_players, 4):
            raise ValueError(f"observation: x has shape {x.shape}, expected {(self.spec.n_players, 4)}")
        if obs.step <= self.prev_step:
            raise ValueError(f"observation: step {obs.step} is not after {self.prev_step}")
        games = redis = failed = 0
        sigma_traj = None
        sp = None
        planned = None
        reselected = False
        plan_mean = self.belief.mean.copy() if self.estimates else None  # the plan's parameters
        gap = None if self.prev_x is None else obs.step - self.prev_step
        if gap is not None and gap > 1 and self.plan_warm is not None:
            # missed observations: the previous plan was shifted for one step only
            self.plan_warm = dynamics.shift_plan(*self.plan_warm, self.spec.dt, gap - 1)
            if self.plan_duals is not None:
                self.plan_duals = shift_duals(*self.plan_duals, self.spec.n_knots, gap - 1)
        if self.estimates and gap is not None and not self.est.bridges(gap):
            # too long without observations to measure across: time update, and from here on
            # as at the first step
            self.belief = self.est.time_update(self.belief, gap)
            self.prev_x, self.sigma_warm, self.sigma_points = None, None, None
        if self.estimates:
            if self.prev_x is not None:
                b = self.est.batch(self.belief, self.prev_x, obs.step, self.sigma_warm,
                                   self.sigma_points, gap)
                extra = cold = ()
                if self.method == "lucidgames":
                    # the paper's order: plan at the current belief mean, then update it, so
                    # the plan rides in the sigma-point batch instead of after it
                    pb = GameProblem(self.spec, x, self._theta_for_plan())
                    extra = (GameJob(f"p{obs.step}", pb, self.plan_warm, self.solver, self.plan_duals),)
                    if self._reselect():
                        cold = (GameJob(f"p{obs.step}-cold", pb, None, self.solver),)
                rep = self._run_batch(b, extra, cold=cold)
                if extra:
                    planned = rep.results.get(extra[0].id)
                if cold:
                    warm_plan = planned
                    planned = lower_potential(warm_plan, rep.results.get(cold[0].id))
                    reselected = planned is not warm_plan and _elsewhere(planned, warm_plan, min(self.spec.radii))
                res: EstimatorStep = self.est.finish(b, rep.results, x)
                self.belief = res.belief
                sigma_traj = shift_trajectories(res.trajectories)
                sp = b.sigma
                games, redis, failed = rep.games, rep.redispatched, rep.failed
            elif self.method == "robust":
                # first step: sigma-point predictions from the prior at the current state
                b = self.est.batch(self.belief, x, obs.step, None)
                rep = self._run_batch(b, shift=0)  # the next step's first batch: the same games
                traj = np.stack([rep.results[j.id].X if rep.results[j.id].solved else rep.results[b.jobs[0].id].X
                                 for j in b.jobs]) if rep.results[b.jobs[0].id].solved else None
                sigma_traj, sp = traj, b.sigma
                games, redis, failed = rep.games, rep.redispatched, rep.failed
        ellipses = None
        fallback = False
        if self.method == "constant-velocity":
            sol, pred = plan_constant_velocity(self.spec, x, self.robot_theta,
                                               self.plan_warm, self.solver)
            sol = _Plan.of(sol)
            prediction = np.concatenate([sol.X, pred], 0)
        else:
            theta = self._theta_for_plan()
            keep = None
            if planned is not None and planned.X is not None:
                sol = _Plan.of(planned)
            else:
                if self.method == "robust" and sigma_traj is not None:
                    keep, ellipses = robust_keep_out(self.spec, sigma_traj, sp.wm, sp.wc, x[0])
                sol = solve_game(GameProblem(self.spec, x, theta, keep), self.plan_warm, self.solver, self.plan_duals)
                if keep is not None and not sol.solved and np.all(np.isfinite(sol.X)) and np.all(np.isfinite(sol.U)):
                    # the keep-out rows are not convex: from a start inside an ellipse the SQP
                    # can stall on their violation; braking straight ahead is outside them all
                    # (robust_keep_out shrank the ellipses to admit it), so start there
                    sol = solve_game(GameProblem(self.spec, x, theta, keep), braking_start(self.spec, x, sol),
                                     self.solver)
                if keep is not None and not (sol.solved and braking_stays_on_road(self.spec, sol.X[0])):
                    # the ellipses made the plan infeasible, or pushed it where braking would
                    # run off the road (into a lane that closes ahead), which undoes the safety
                    # the ellipses are for: plan without them this step
                    fallback = True
                    sol = solve_game(GameProblem(self.spec, x, theta), self.plan_warm, self.solver, self.plan_duals)
                sol = _Plan.of(sol)
            prediction = sol.X
        games += planned is None
        if self.method == "lucidgames" and sol.solved and (self.prev_x is None or reselected):
            # the next step's sigma-point games start from this state around this belief
            # mean: the plan's game is their central one, and a warm start for all of them
            # (a cold start took 3 to 20 iterations there, and a round of its own); after a
            # reselection, so that the estimator's games leave the old equilibrium with the plan
            duals = None if sol.dual_dynamics is None else (sol.dual_dynamics, sol.dual_inequality)
            n_sigma = 2 * self.est.space.q + 1
            self.sigma_warm = [((sol.X, sol.U), duals)] * n_sigma
            self.sigma_points = np.tile(plan_mean, (n_sigma, 1))
        self.unsolved = 0 if sol.solved else self.unsolved + 1
        stuck = None
        if self.stuck_steps and self.unsolved >= self.stuck_steps and self.method != "constant-velocity":
            stuck, _ = plan_constant_velocity(self.spec, x, self.robot_theta, None, self.solver)
            stuck = stuck if stuck.solved else None
        plan = sol.X[0]
        if stuck is not None:
            u, plan = stuck.U[0, 0].copy(), stuck.X[0]
            # the joint game starts afresh next step: its last start did not converge
            self.plan_warm = self.plan_duals = None
        # an unconverged plan from this state still beats an old one, unless it is far off
        elif sol.solved or np.all(np.isfinite(sol.U)) and sol.max_violation < PLAN_VIOLATION_LIMIT:
            u = sol.U[0, 0].copy()
            self.plan_warm = dynamics.shift_plan(sol.X, sol.U, self.spec.dt)
            self.plan_duals = (None if sol.dual_dynamics is None else
                               shift_duals(sol.dual_dynamics, sol.dual_inequality, self.spec.n_knots))
        elif self.plan_warm is not None:
            u = self.plan_warm[1][0, 0].copy()  # keep following the previous plan
            self.plan_warm = dynamics.shift_plan(*self.plan_warm, self.spec.dt)
            self.plan_duals = None
        else:
            u = np.array([0.0, -1.0])  # no plan at all: straight, gentle braking
        self.prev_x, self.prev_step = x, obs.step
        self.steps_planned += 1
        return StepOutput(obs.step, obs.t, u, plan.copy(), prediction, self.belief if self.estimates or self.method == "prior" else None,
                          ellipses, sigma_traj, time.perf_counter() - t0, games, redis, failed,
                          sol.status, fallback, stuck is not None, reselected)


def _elsewhere(a: GameResult, b: GameResult | None, distance: float) -> bool:
    """Whether plan a has some car at some knot more than `distance` [m] from where plan b
    has it, along x or y (True without b)."""
    return b is None or b.X is None or bool(np.max(np.abs(a.X - b.X)[..., :2]) > distance)


def lower_potential(a: GameResult | None, b: GameResult | None) -> GameResult | None:
    """Of two solutions of one game, the solved one of lower potential (a on a tie)."""
    if b is None or not b.solved:
        return a
    if a is None or not a.solved:
        return b
    return b if b.potential < a.potential - 1e-9 * max(1.0, abs(a.potential)) else a


@dataclass(frozen=True)
class _Plan:
    """What the coordinator needs of a plan, solved here (GameSolution) or on a worker
    (GameResult)."""

    X: np.ndarray
    U: np.ndarray
    status: str
    max_violation: float
    dual_dynamics: np.ndarray | None
    dual_inequality: np.ndarray | None

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    @classmethod
    def of(cls, s) -> "_Plan":
        status = s.status.value if hasattr(s.status, "value") else s.status
        return cls(s.X, s.U, status, s.max_violation, s.dual_dynamics, s.dual_inequality)


def belief_snapshot(core: CoordinatorCore, scene: str, out: StepOutput | None) -> dict:
    b = core.belief if core.method != "oracle" else Belief(core.theta_true[1:].ravel(), np.zeros((core.est.space.q,) * 2))
    return belief_map(scene, -1 if out is None else out.step, 0.0 if out is None else out.t,
                      core.est.space.agents, core.est.space.names, b.mean, b.cov)


class CoordinatorService:
    """Binds a core to Zenoh: observations in, control/belief/prediction out, belief queryable."""

    def __init__(self, session: zenoh.Session, namespace: str, scene: str, core: CoordinatorCore,
                 on_step: Callable[[StepOutput], None] | None = None):
        self.session, self.ns, self.scene, self.core, self.on_step = session, namespace, scene, core, on_step
        self._inbox: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._belief = belief_snapshot(core, scene, None)
        self._sub = session.declare_subscriber(keys.observation(namespace, scene), direct_callback(self._on_obs))
        self._qbl = session.declare_queryable(keys.belief(namespace, scene), self._on_belief_query)
        self.errors = 0
        self.skipped = 0  # valid observations passed over for a newer one that queued behind them

    def _on_obs(self, sample: zenoh.Sample):
        self._inbox.put(sample.payload.to_bytes())

    def _on_belief_query(self, query: zenoh.Query):
        with self._lock:
            snap = self._belief
        try:
            fmt = query.parameters.get("format")
            if fmt == "json":
                query.reply(query.key_expr, json.dumps(snap).encode(), encoding=zenoh.Encoding("application/json"))
            elif fmt in (None, "msgpack"):
                query.reply(query.key_expr, pack(snap), encoding=zenoh.Encoding("application/msgpack"))
            else:
                query.reply_err(f"unknown format {fmt!r}; use msgpack or json".encode())
        finally:
            query.drop()

    def _error(self, message: str, step: int | None = None):
        self.errors += 1
        self.session.put(keys.coordinator_error(self.ns, self.scene), encode_error("observation", message, step))

    def handle(self, payload: bytes) -> StepOutput | None:
        step = None
        try:
            obs = decode_observation(payload, self.core.spec.n_players)
            if obs.scene != self.scene:
                raise DecodeError(f"observation.scene: {obs.scene!r} is not this coordinator's {self.scene!r}")
            step = obs.step
            out = self.core.step(obs)
        except (DecodeError, ValueError) as exc:
            self._error(str(exc), step)
            return None
        except Exception as exc:  # a bug in one step must not stop the service
            self._error(f"step failed: {type(exc).__name__}: {exc}", step)
            return None
        ns, sc = self.ns, self.scene
        self.session.put(keys.control(ns, sc), encode_control(Control(sc, out.step, out.u, out.plan)))
        snap = belief_snapshot(self.core, sc, out)
        with self._lock:
            self._belief = snap
        self.session.put(keys.belief(ns, sc), pack(snap))
        ell = out.ellipses
        self.session.put(keys.prediction(ns, sc), encode_prediction(
            sc, out.step, out.t, out.prediction,
            out.sigma_trajectories if out.sigma_trajectories is not None else np.zeros((0,) + out.prediction.shape),
            None if ell is None else ell.centers, None if ell is None else ell.shapes))
        if self.on_step is not None:
            self.on_step(out)
        return out

    def newest(self, first: bytes) -> bytes | None:
        """`first` and whatever queued behind it while a step ran: a source that publishes
        faster than the steps run would otherwise be answered later and later. Only the
        newest valid observation gets a step (the estimator measures across the gap); the
        ones that do not decode are reported as errors."""
        pending = [first]
        while True:
            try:
                pending.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        if len(pending) == 1:
            return first
        best, best_step, valid = None, None, 0
        for payload in pending:
            try:
                obs = decode_observation(payload, self.core.spec.n_players)
                if obs.scene != self.scene:
                    raise DecodeError(f"observation.scene: {obs.scene!r} is not this coordinator's {self.scene!r}")
            except (DecodeError, ValueError) as exc:
                self._error(str(exc))
                continue
            valid += 1
            if best is None or obs.step > best_step:
                best, best_step = payload, obs.step
        self.skipped += max(0, valid - 1)
        return best

    def serve(self, stop: threading.Event):
        while not stop.is_set():
            try:
                payload = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            payload = self.newest(payload)
            if payload is not None:
                self.handle(payload)

    def close(self):
        self._sub.undeclare()
        self._qbl.undeclare()
