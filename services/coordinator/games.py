"""The games a coordinator step sends to the pool: a sigma-point batch with the plan's games
riding along, or the plan's alone; the warm starts their solutions give the next step; and the
next step's batch, solved ahead.

The estimator's games of step t are played from the state of step t-1 at the belief of step
t-1: everything they need is known when step t-1 ends. The coordinator starts them then, in a
thread of their own (`SolvedAhead`), and at step t waits only for its plan before the control
goes out; the measurement update follows, once the batch is in."""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.protocol.solution import SolveStatus
from lucidgames.services.dispatch.deadline import Deadline
from lucidgames.services.dispatch.report import BatchReport, merge_reports
from lucidgames.services.estimation.estimator import SigmaBatch
from lucidgames.workers import dynamics
from lucidgames.workers.layout import shift_duals

from .state import ESTIMATE_WINDOW, SigmaWarm, StepClock

# solve_batch(jobs, deadline=..., urgent=...) -> BatchReport: the pool (a dispatcher) or a
# solver in process; it may be called from two threads at once (the batch solved ahead)
BatchSolver = Callable[..., BatchReport]


def stopped_short(r: GameResult) -> bool:
    """A game stopped at its budget, of time or iterations, with a finite iterate."""
    return (r.status in (SolveStatus.TIME_LIMIT.value, SolveStatus.MAX_ITERATIONS.value)
            and r.X is not None and r.U is not None
            and bool(np.all(np.isfinite(r.X)) and np.all(np.isfinite(r.U))))


class Games:
    """Sends a step's games through `solve_batch`; holds no state of the step."""

    def __init__(self, spec: GameSpec, solve_batch: BatchSolver):
        self.spec, self.solve_batch = spec, solve_batch

    def solve(self, jobs: list[GameJob], deadline=None, urgent: bool = False) -> BatchReport:
        kw = {} if deadline is None else {"deadline": deadline}
        if urgent:
            kw["urgent"] = True
        return self.solve_batch(jobs, **kw)

    def sigma(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
              as_is: tuple[GameJob, ...] = (), deadline=None, on_central=None) -> tuple[BatchReport, SigmaWarm]:
        """A sigma-point batch with `extra` and `as_is` games riding along (the extra ones warm-started
        from the central game when it goes first, the others as they are): (its report, each sigma
        game's solution shifted `shift` knots as the next step's warm start). shift defaults to
        the batch's gap (a first batch at the current state is followed by one from the same
        state: 0). `on_central(result)` hears of the central game when it goes first."""
        k = int(round(b.gap)) if shift is None else shift
        if b.central_first:
            rep = self._central_first(b, extra, as_is, k, deadline, on_central)
        else:
            rep = self.solve(list(b.jobs) + list(extra) + list(as_is), deadline)
        res = [rep.results.get(j.id) for j in b.jobs]
        # a game stopped at its budget is no measurement, but where it got to is a better
        # start for the next step's game than a cold one
        done = [i for i, r in enumerate(res) if r is not None and (r.solved or stopped_short(r))]
        warm: list = [None] * len(res)  # per sigma index; a failed one starts cold next step
        if done:
            # one shift for all the plans (the dynamics broadcast over leading axes)
            Xs, Us = dynamics.shift_plan(np.stack([res[i].X for i in done]), np.stack([res[i].U for i in done]),
                                         self.spec.dt, k)
            for n, i in enumerate(done):
                warm[i] = ((Xs[n], Us[n]), self.shifted_duals(res[i], k))
        return rep, SigmaWarm(tuple(warm), b.sigma.points)

    def _central_first(self, b: SigmaBatch, extra, as_is, k: int, deadline, on_central) -> BatchReport:
        """After a large update no earlier game is near the new sigma points, but the central
        game, solved first, is: the others then start warm from it (about half the work)."""
        first = self.solve([b.jobs[0]], deadline)
        r0 = first.results.get(b.jobs[0].id)
        if on_central is not None:
            on_central(r0)
        if r0 is not None and r0.solved:
            b = b.rewarm(r0)
            extra = tuple(self.from_central(j, r0, k) for j in extra)
        return merge_reports(first, self.solve(list(b.jobs[1:]) + list(extra) + list(as_is), deadline))

    def from_central(self, job: GameJob, r0: GameResult, k: int) -> GameJob:
        """The plan's job warm-started from the central game's solution, `k` knots on: it was
        solved at the plan's parameters, from the state before."""
        return replace(job, warm_start=dynamics.shift_plan(r0.X, r0.U, self.spec.dt, k),
                       warm_duals=self.shifted_duals(r0, k))

    def shift_warm(self, warm: SigmaWarm, k: int) -> SigmaWarm:
        """Sigma-point warm starts k more knots on (a late update's, for the state now)."""
        if k <= 0:
            return warm
        n = self.spec.n_knots
        starts = tuple(None if w is None else (dynamics.shift_plan(*w[0], self.spec.dt, k),
                                               None if w[1] is None else shift_duals(*w[1], n, k))
                       for w in warm.starts)
        return SigmaWarm(starts, warm.points)

    def shifted_duals(self, r, k: int = 1):
        """A solution's multipliers shifted k knots, or None if it has none."""
        if r.dual_dynamics is None:
            return None
        return shift_duals(r.dual_dynamics, r.dual_inequality, self.spec.n_knots, k)

class PendingBatch:
    """`run(on_central)` solves `batch` in a daemon thread; it calls `on_central(result)` with
    the central game's result when it solves that game first (`SigmaBatch.central_first`)."""

    def __init__(self, batch: SigmaBatch, gap: float, run: Callable[[Callable[[GameResult | None], None]], object],
                 deadline: Deadline | None = None):
        self.batch, self.gap, self.deadline = batch, gap, deadline
        self.started = time.monotonic()
        self._done, self._central_in = threading.Event(), threading.Event()
        self._central: GameResult | None = None
        self._value, self._error = None, None
        threading.Thread(target=self._run, args=(run,), daemon=True, name="lucidgames-pending-batch").start()

    @property
    def x_prev(self) -> np.ndarray:
        return self.batch.x_prev

    def _on_central(self, result: GameResult | None) -> None:
        self._central = result
        self._central_in.set()

    def _run(self, run) -> None:
        try:
            self._value = run(self._on_central)
        except BaseException as exc:  # raised again in the thread that waits for it
            self._error = exc
        finally:
            self._central_in.set()
            self._done.set()

    def regap(self, gap: float) -> None:
        """Measure this batch against an observation `gap` knots after its start instead of the
        gap expected: its games, played from x_prev, are the same; only the measurement model's
        time changes (its sigma points keep the expected gap's process noise)."""
        if gap != self.gap:
            self.batch, self.gap = replace(self.batch, gap=gap), gap

    def central(self, until: float | None = None) -> GameResult | None:
        """The central game's result once it is in, if the batch solves it first; else None at
        once. None too if it is not in by `until` (time.monotonic() [s]; None: no limit)."""
        if not self.batch.central_first:
            return None
        if not self._central_in.wait(seconds_left(until)):
            return None
        return self._central

    def done(self) -> bool:
        return self._done.is_set()

    def result(self, until: float | None = None):
        """What `run` returned (a BatchReport and what goes with it), once the batch is in; None
        if it is not in by `until` (time.monotonic() [s]; None: no limit)."""
        if not self._done.wait(seconds_left(until)):
            return None
        if self._error is not None:
            raise self._error
        return self._value


def seconds_left(until: float | None) -> float | None:
    """[s] from now to `until` (never negative), or None for no limit."""
    return None if until is None else max(0.0, until - time.monotonic())



class SolvedAhead:
    """The next step's batch, solved ahead: `start` it when a step ends, `take` it when the next
    observation comes (only if it was started from that observation's previous state for its gap;
    any other is dropped, its answers come to nobody). `taken` counts the steps that had one."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._pending: PendingBatch | None = None
        self.taken = 0

    def start(self, batch: SigmaBatch, games: Games, clock: StepClock) -> None:
        """Solve `batch`, for an observation `batch.gap` knots on, in a thread of its own."""
        due = clock.next_estimate_due()
        deadline = None if due is None else Deadline(due)
        self._pending = PendingBatch(batch, batch.gap, lambda on_central: games.sigma(
            batch, deadline=deadline, on_central=on_central), deadline)

    def drop(self) -> None:
        self._pending = None

    def take(self, gap: float | None, prev_x: np.ndarray | None, clock: StepClock,
             bridges: Callable[[float], bool]) -> PendingBatch | None:
        """The batch for an observation `gap` knots after prev_x (M, 4), if one was started from
        prev_x for a gap within half a knot of it and the estimator measures across that gap (a
        sensor's jitter changes only the measurement's time, `PendingBatch.regap`; a missed
        observation, the process noise its sigma points were drawn with: that batch is dropped)."""
        p, self._pending = self._pending, None
        if (p is None or gap is None or prev_x is None or not np.array_equal(p.x_prev, prev_x) or not bridges(gap)
                or abs(gap - p.gap) >= 0.5):
            return None
        p.regap(gap)
        if p.deadline is not None and clock.estimate_due is not None:
            # now it is known: the estimator's window from this observation, but never less
            # than that from the batch's own start (an observation that queued behind the step before)
            p.deadline.move(max(clock.estimate_due, p.started + ESTIMATE_WINDOW * clock.deadline_s_now))
        self.taken += 1
        return p
