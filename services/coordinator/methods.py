"""The coordinator's methods as strategies of one small interface.

A step is `estimate` (what the games of this step say about the agents), then `plan` (the
robot's plan and the prediction of the others), then, for a batch solved ahead, `measure` (the
update, after the control), then `reseed` (the sigma-point games' next warm starts, if the plan
gives better ones). Each reads a `StepContext` and returns a value; the core applies it.

- `lucidgames`: UKF estimate, the plan at the belief mean riding in the sigma-point batch;
- `robust`: the same, the plan solved after the update with safety ellipses around the
  sigma-point predictions (its batch solved ahead too, the plan waiting for it);
- `oracle`: the game at the agents' true parameters;
- `prior`: the game at the belief frozen at the prior;
- `constant-velocity`: agents on straight constant-speed lines, the robot plans around them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lucidgames.protocol.game import GameProblem, GameSpec
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.protocol.solution import SolverOptions, SolveStatus
from lucidgames.services.dispatch.report import MISSED_DEADLINE, BatchReport, merge_reports
from lucidgames.services.estimation.estimator import Belief, Estimator, EstimatorStep, SigmaBatch
from lucidgames.services.estimation.ukf import SigmaPoints
from lucidgames.services.planning.planner import (Ellipses, escape_start, braking_stays_on_road,
                                                  plan_constant_velocity, robust_keep_out, shift_trajectories)
from lucidgames.services.planning.safety import minimal_risk_plan
from lucidgames.workers.solver import solve_game

from .games import Games, PendingBatch
from .relinearize import relinearized
from .reselect import Reselection, elsewhere, lower_potential, rewarmed
from .state import SigmaWarm, StepClock, WarmStarts

@dataclass(frozen=True)
class StepContext:
    """One step as a method sees it: the observed state x (M, 4), the core's state at that point
    (read only), and the pool and clock to solve with. A method returns what it found; the core
    applies it."""

    spec: GameSpec  # the plan's games' (the robot's radius may have a margin: safety.execution_spec)
    x: np.ndarray
    # (M, 4) where the plan starts: x moved on by the control's expected latency (the robot under
    # the control it applies until the new one comes, the others at constant velocity), or x
    x_plan: np.ndarray
    step: int
    t: float  # [s] the observation's time
    gap: float | None  # knots since the previous observation (None: none to measure from)
    prev_x: np.ndarray | None  # (M, 4) the previous observation's state, if the update measures from it
    belief: Belief
    warm: WarmStarts
    plan_theta: np.ndarray  # (M, 3) the parameters the plan's game is solved at
    robot_theta: np.ndarray  # (3,)
    solver: SolverOptions
    reselection: Reselection  # the core's cold starts of the plan's game (services.coordinator.reselect)
    ahead: PendingBatch | None  # this step's batch, solved ahead
    estimator: Estimator
    games: Games
    clock: StepClock
    # why the estimator takes no games this step (an earlier step's batch is still out, or its
    # update landed now); None: it does
    rest: str | None = None
    seen: "SeenSigma | None" = None  # the newest sigma-point predictions, from an earlier step
    x_var: np.ndarray | None = None  # (M, 4) x's uncertainty beyond the measurement noise (tracker.variances)
    steps_planned: int = 0  # the core's steps before this one

    def sigma_batch(self, x_from: np.ndarray, warm: SigmaWarm | None, gap: float = 1) -> SigmaBatch:
        """The sigma-point games of this step's belief, played from x_from (M, 4) for an
        observation `gap` knots on."""
        starts, points = (None, None) if warm is None else (list(warm.starts), warm.points)
        return self.estimator.batch(self.belief, x_from, self.step, starts, points, gap, robot_theta=self.robot_theta)

    def solve_sigma(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
                    as_is: tuple[GameJob, ...] = ()) -> tuple[BatchReport, SigmaWarm]:
        return self.games.sigma(b, extra, shift, as_is, self.clock.games_due)

    def reselect_jobs(self, pb: GameProblem, plan_job: GameJob) -> tuple[tuple[GameJob, ...], BatchReport | None]:
        """A cold solve of the plan's game started now, on this step of the core's schedule; and
        (the plan's job again from the cold start of RESELECT_LAG steps before, if it solved;
        that cold start's report, counted with this step's games)."""
        r, n = self.reselection, self.steps_planned
        if r.due(n) and self.warm.plan is not None:
            r.start(GameJob(f"p{self.step}-cold", pb, None, self.solver), n, self.t, self.games)
        c = r.take(n, self.t, self.spec.dt, self.clock.wait_due)
        if c is None:
            return (), None
        return ((rewarmed(plan_job, c, self.games),) if c.usable(self.spec.n_knots) else ()), c.report

    def solve_plan(self, jobs: list[GameJob]) -> BatchReport:
        """The plan's games, urgent: the workers serve them before a batch solved ahead."""
        return self.games.solve(jobs, self.clock.games_due, urgent=True)

    def from_central(self, job: GameJob, r0: GameResult, k: int) -> GameJob:
        return self.games.from_central(job, r0, k)

    def local_options(self) -> SolverOptions:
        return self.clock.local_options(self.solver)

    def out_of_time(self) -> bool:
        return self.clock.out_of_time()


@dataclass(frozen=True)
class SeenSigma:
    """Sigma-point predictions (S, M, N, 4) from the state observed at time t [s], with their
    UKF weights wm, wc (S,)."""

    t: float
    trajectories: np.ndarray
    wm: np.ndarray
    wc: np.ndarray

    def at(self, t: float, dt: float) -> np.ndarray:
        """The predictions from time t [s] on: whole knots on from their start (none before it)."""
        X = self.trajectories
        for _ in range(min(int(round(max(0.0, t - self.t) / dt)), X.shape[-2] - 2)):
            X = shift_trajectories(X)
        return X


FIRST_UPDATE = "none: the first observation (of this scene, or after a gap) sets where measuring starts"


@dataclass(frozen=True)
class Plan:
    """What the coordinator needs of a plan, solved here (GameSolution) or on a worker
    (GameResult): X (M, N, 4), U (M, N-1, 2)."""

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
    def of(cls, s) -> "Plan":
        status = s.status.value if hasattr(s.status, "value") else s.status
        return cls(s.X, s.U, status, s.max_violation, s.dual_dynamics, s.dual_inequality)


@dataclass(frozen=True)
class Estimate:
    """What a step's estimation found: the new belief and sigma warm starts for the core to keep
    (None: unchanged), and what it hands to the planning."""

    belief: Belief | None = None  # after the measurement update
    sigma_warm: SigmaWarm | None = None  # the next step's sigma-point warm starts
    planned: GameResult | None = None  # the plan's game, solved in the batch
    reselected: bool = False  # the plan is the cold start's equilibrium (RESELECT_STEPS)
    sigma_trajectories: np.ndarray | None = None  # (S, M, N, 4) from the current state
    sigma: SigmaPoints | None = None
    games: int = 0
    redispatched: int = 0
    failed: int = 0
    unsolved: int = 0  # games answered without converging: no measurement, and never a plan
    update: str = "none: this method estimates nothing"  # the measurement update, done or why not
    late: int = 0  # games failed at the step's deadline
    inflated: tuple[int, ...] = ()  # agents whose covariance the innovation gate widened
    nis: np.ndarray | None = None  # (A,) see `EstimatorStep`; None without an update
    information: np.ndarray | None = None  # (A, 3)
    # the batch solved ahead for this step and the plan's own report: the update waits for the
    # batch, after the control (`measure`)
    pending: PendingBatch | None = None
    plan_report: BatchReport | None = None


@dataclass(frozen=True)
class Planned:
    plan: Plan
    prediction: np.ndarray  # (M, N, 4) the joint trajectory (the agents' rows are the prediction)
    ellipses: Ellipses | None = None
    robust_fallback: bool = False  # the ellipses were dropped this step


class Method:
    """A method that plans at a fixed parameter belief (the prior's mean) and estimates nothing."""

    name = "prior"
    estimates = False
    reports_belief = True
    pipelines = False  # its next step's games can be solved ahead (services.coordinator.games)

    def estimate(self, ctx: StepContext) -> Estimate:
        return Estimate()

    def plan(self, ctx: StepContext, est: Estimate) -> Planned:
        late = out_of_time(ctx)  # no time left to start a solve
        if late is not None:
            return late
        sol = solve_game(GameProblem(ctx.spec, ctx.x_plan, ctx.plan_theta), ctx.warm.plan, ctx.local_options(),
                         ctx.warm.plan_duals)
        return stopped_at_budget(ctx, sol) or Planned(Plan.of(sol), sol.X)

    def measure(self, ctx: StepContext, est: Estimate, got) -> Estimate:
        """The update from `got`, what the batch solved ahead (`est.pending`) returned."""
        return est

    def reseed(self, ctx: StepContext, sol: Plan, plan_mean: np.ndarray | None, est: Estimate) -> SigmaWarm | None:
        return None


class Oracle(Method):
    name = "oracle"
    reports_belief = False


class ConstantVelocity(Method):
    name = "constant-velocity"
    reports_belief = False

    def plan(self, ctx, est):
        sol, pred = plan_constant_velocity(ctx.spec, ctx.x_plan, ctx.robot_theta, ctx.warm.plan, ctx.local_options())
        return stopped_at_budget(ctx, sol) or Planned(Plan.of(sol), np.concatenate([sol.X, pred], 0))


def unsolved(rep: BatchReport) -> int:
    """A batch's games answered without converging (max_iterations, time_limit, ...)."""
    return sum(1 for r in rep.results.values() if not r.solved and r.status != "error")


def measured(ctx: StepContext, rep: BatchReport, warm: SigmaWarm, b: SigmaBatch, **more) -> Estimate:
    """The measurement update from a batch's results (Algorithm 1's update of the paper)."""
    res: EstimatorStep = ctx.estimator.finish(b, rep.results, ctx.x, ctx.x_var)
    res, rep = relinearized(ctx, b, res, rep)
    return Estimate(belief=res.belief, sigma_warm=warm, sigma_trajectories=shift_trajectories(res.trajectories),
                    sigma=b.sigma, games=rep.games, redispatched=rep.redispatched, failed=rep.failed,
                    unsolved=unsolved(rep),
                    inflated=res.inflated, late=rep.late, nis=res.nis, information=res.information,
                    update="done" if res.updated else f"skipped: {res.why_not}", **more)


class Lucidgames(Method):
    name = "lucidgames"
    estimates = True
    pipelines = True

    def estimate(self, ctx):
        if ctx.prev_x is None:
            return Estimate(update=FIRST_UPDATE)
        # the paper's order: plan at the current belief mean, then update it, so the plan
        # rides in the sigma-point batch instead of after it, or goes alone beside the batch
        # solved ahead for this step
        pb = GameProblem(ctx.spec, ctx.x_plan, ctx.plan_theta)
        plan_job = GameJob(f"p{ctx.step}", pb, ctx.warm.plan, ctx.solver, ctx.warm.plan_duals)
        again, landed = ctx.reselect_jobs(pb, plan_job)
        ahead = ctx.ahead
        if ctx.rest is not None:  # the plan's games alone, the estimator resting
            rep = ctx.solve_plan([plan_job, *again])
        elif ahead is None:
            b = ctx.sigma_batch(ctx.prev_x, ctx.warm.sigma, ctx.gap)
            rep, warm = ctx.solve_sigma(b, (plan_job,), as_is=again)
        else:
            # as in a batch solved now, the plan starts from it, if it is in while there is time
            central = ahead.central(ctx.clock.wait_due)
            if central is not None and central.solved:
                plan_job = ctx.from_central(plan_job, central, int(round(ahead.gap)))
            rep = ctx.solve_plan([plan_job, *again])
        if landed is not None:
            rep = merge_reports(rep, landed)
        planned = rep.results.get(plan_job.id)
        reselected = False
        if again:
            warm_plan = planned
            planned = lower_potential(warm_plan, rep.results.get(again[0].id))
            reselected = planned is not warm_plan and elsewhere(planned, warm_plan, min(ctx.spec.radii))
        if ctx.rest is not None:
            return Estimate(planned=planned, reselected=reselected, games=rep.games, failed=rep.failed,
                            unsolved=unsolved(rep), late=rep.late, update=ctx.rest)
        if ahead is not None:
            return Estimate(planned=planned, reselected=reselected, pending=ahead, plan_report=rep)
        return measured(ctx, rep, warm, b, planned=planned, reselected=reselected)

    def measure(self, ctx, est, got):
        """The update from the batch solved ahead, once it is in (after the control)."""
        rep, warm = got
        return measured(ctx, merge_reports(rep, est.plan_report), warm, est.pending.batch, planned=est.planned,
                        reselected=est.reselected)

    def plan(self, ctx, est):
        if est.planned is not None and est.planned.X is not None:
            sol = Plan.of(est.planned)
            return Planned(sol, sol.X)
        if est.planned is not None and est.planned.error == MISSED_DEADLINE and ctx.warm.plan is not None:
            # no time left to solve it here: the previous plan, shifted a knot, is followed
            return previous_plan(ctx)
        return super().plan(ctx, est)

    def reseed(self, ctx, sol, plan_mean, est):
        if not (sol.solved and (ctx.prev_x is None or est.reselected)):
            return None
        # the next step's sigma-point games start from this state around this belief mean: the
        # plan's game is their central one, and a warm start for all of them; after a
        # reselection, so that the estimator's games leave the old equilibrium too
        duals = None if sol.dual_dynamics is None else (sol.dual_dynamics, sol.dual_inequality)
        n_sigma = 2 * ctx.estimator.space.q + 1
        return SigmaWarm((((sol.X, sol.U), duals),) * n_sigma, np.tile(plan_mean, (n_sigma, 1)))


class Robust(Method):
    name = "robust"
    estimates = True
    pipelines = True  # its plan needs the update, but the batch behind it can be solved ahead

    def estimate(self, ctx):
        if ctx.rest is not None:
            return self._seen(ctx, update=ctx.rest)
        if ctx.prev_x is not None:
            if ctx.ahead is not None:
                # the plan needs the update; waited for while the plan still has time, else it
                # goes around the newest predictions and the update follows the control
                got = ctx.ahead.result(ctx.clock.wait_due)
                if got is None:
                    return replace(self._seen(ctx), pending=ctx.ahead)
                rep, warm = got
                return measured(ctx, rep, warm, ctx.ahead.batch)
            b = ctx.sigma_batch(ctx.prev_x, ctx.warm.sigma, ctx.gap)
            return measured(ctx, *ctx.solve_sigma(b), b)
        # first step: sigma-point predictions from the prior at the current state
        b = ctx.sigma_batch(ctx.x, None)
        rep, warm = ctx.solve_sigma(b, shift=0)  # the next step's first batch: the same games
        central = rep.results[b.jobs[0].id]
        traj = (np.stack([rep.results[j.id].X if rep.results[j.id].solved else central.X for j in b.jobs])
                if central.solved else None)
        return Estimate(sigma_warm=warm, sigma_trajectories=traj, sigma=b.sigma, games=rep.games,
                        redispatched=rep.redispatched, failed=rep.failed, unsolved=unsolved(rep),
                        update=FIRST_UPDATE)

    @staticmethod
    def _seen(ctx: StepContext, **more) -> Estimate:
        """No new predictions this step: the newest ones, read from now on (none: the plan goes
        without ellipses)."""
        s = ctx.seen
        if s is None:
            return Estimate(**more)
        return Estimate(sigma_trajectories=s.at(ctx.t, ctx.spec.dt),
                        sigma=SigmaPoints(np.empty((len(s.wm), 0)), s.wm, s.wc), **more)

    def measure(self, ctx, est, got):
        rep, warm = got
        return measured(ctx, rep, warm, est.pending.batch)

    def plan(self, ctx, est):
        if est.sigma_trajectories is None:
            return super().plan(ctx, est)
        spec, x, theta = ctx.spec, ctx.x_plan, ctx.plan_theta
        # the ellipses leave the minimal-risk manoeuvre open: braking in the lane, not straight
        # ahead along a heading that may point into the next lane
        U_esc, X_esc = minimal_risk_plan(spec, x)
        keep, ellipses = robust_keep_out(spec, est.sigma_trajectories, est.sigma.wm, est.sigma.wc, X_esc[1:, :2],
                                         ctx.x_var)
        problem = GameProblem(spec, x, theta, keep)
        sol = solve_game(problem, ctx.warm.plan, ctx.local_options(), ctx.warm.plan_duals)
        if not sol.solved and not ctx.out_of_time() and np.all(np.isfinite(sol.X)) and np.all(np.isfinite(sol.U)):
            # the keep-out rows are not convex: from a start inside an ellipse the SQP can
            # stall on their violation; the manoeuvre is outside them all, so start there
            sol = solve_game(problem, escape_start(X_esc, U_esc, sol), ctx.local_options())
        fallback = not (sol.solved and braking_stays_on_road(spec, sol.X[0]))
        if fallback and not ctx.out_of_time():
            # the ellipses made the plan infeasible, or pushed it where braking would run off
            # the road (into a lane that closes ahead), which undoes the safety the ellipses
            # are for: plan without them this step
            sol = solve_game(GameProblem(spec, x, theta), ctx.warm.plan, ctx.local_options(), ctx.warm.plan_duals)
        return stopped_at_budget(ctx, sol) or Planned(Plan.of(sol), sol.X, ellipses, fallback)


def previous_plan(ctx: StepContext) -> Planned:
    """This step's plan could not be had in time: its status says so (the core then steers from
    the newest checked plan, read at this time), the previous one shifted a knot stands in as the
    prediction."""
    X, U = ctx.warm.plan
    return Planned(Plan(X, U, "missed_deadline", np.inf, None, None), X)


def out_of_time(ctx: StepContext) -> Planned | None:
    """The previous plan if the step's time is up and there is one; else None."""
    return previous_plan(ctx) if ctx.out_of_time() and ctx.warm.plan is not None else None


def stopped_at_budget(ctx: StepContext, sol) -> Planned | None:
    """The previous plan if this step's solve stopped at its budget and there is one; else None
    (a plan that converged stands, however late: its time is spent either way)."""
    late = sol.status is SolveStatus.TIME_LIMIT and ctx.warm.plan is not None
    return previous_plan(ctx) if late else None


METHODS = {m.name: m for m in (Lucidgames(), Robust(), Oracle(), Method(), ConstantVelocity())}

