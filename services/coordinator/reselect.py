"""The plan's equilibrium reselected from a cold start, solved beside the steps that follow.

A plan warm-started step after step stays on the equilibrium the prior's first steps chose.
Every RESELECT_STEPS steps over the first RESELECT_UNTIL, the plan's game is also solved from
a cold start. That solve takes three to five times the iterations of a warm-started game, so it
is not waited for: it runs in a thread of its own while the next RESELECT_LAG - 1 steps go on,
and RESELECT_LAG steps after its start its solution, shifted to the state of then, warm-starts a
second plan game beside that step's own. The plan of lower potential is kept
(docs/design.md). In lock-step the step it lands at waits for it, so that results never
depend on the machine's speed."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.services.dispatch.report import BatchReport
from lucidgames.workers import dynamics

from .games import Games, seconds_left

RESELECT_STEPS = 5
RESELECT_UNTIL = 40
RESELECT_LAG = 2  # steps from a cold start to the step whose plan it is compared with


class ColdStart:
    """One cold solve of the plan's game, started at step n from the state at time t [s]."""

    def __init__(self, job: GameJob, n: int, t: float, games: Games):
        self.job, self.n, self.t = job, n, t
        self._done = threading.Event()
        self._report: BatchReport | None = None
        threading.Thread(target=self._run, args=(games,), daemon=True, name="lucidgames-cold-start").start()

    def _run(self, games: Games) -> None:
        try:
            self._report = games.solve([self.job])
        except Exception:  # the pool's failure is the step's to see; here only no candidate
            self._report = None
        finally:
            self._done.set()

    def report(self, until: float | None = None) -> BatchReport | None:
        """Its report once in; None if it is not in by `until` (time.monotonic() [s]; None: no
        limit) or the pool failed."""
        return self._report if self._done.wait(seconds_left(until)) else None


@dataclass(frozen=True)
class Candidate:
    """A cold start's report, its job's id and the knots from its start to this step's."""

    report: BatchReport
    job_id: str
    knots: int

    @property
    def result(self) -> GameResult | None:
        return self.report.results.get(self.job_id)

    def usable(self, n_knots: int) -> bool:
        """Whether it solved, with a plan that reaches past this step's start."""
        r = self.result
        return r is not None and r.solved and 0 < self.knots <= n_knots - 2


class Reselection:
    """A core's cold starts under way, oldest first."""

    def __init__(self, every: int, lag: int = RESELECT_LAG):
        self.every, self.lag = every, lag
        self._pending: deque[ColdStart] = deque()

    def due(self, n: int) -> bool:
        """Whether the core's n-th step (0: the first) starts a cold solve of its plan's game."""
        return bool(self.every) and 0 < n <= RESELECT_UNTIL and n % self.every == 0

    def start(self, job: GameJob, n: int, t: float, games: Games) -> None:
        self._pending.append(ColdStart(job, n, t, games))

    def take(self, n: int, t: float, dt: float, until: float | None = None) -> Candidate | None:
        """The cold start begun `lag` steps before step n, once in (waited for until `until`),
        with the knots from its start to time t [s]; earlier ones are dropped."""
        while self._pending and self._pending[0].n < n - self.lag:
            self._pending.popleft()
        if not self._pending or self._pending[0].n != n - self.lag:
            return None
        cold = self._pending.popleft()
        rep = cold.report(until)
        return None if rep is None else Candidate(rep, cold.job.id, int(round((t - cold.t) / dt)))


def rewarmed(plan_job: GameJob, c: Candidate, games: Games) -> GameJob:
    """This step's plan job started from the cold start's solution `c.knots` knots on."""
    X, U = dynamics.shift_plan(c.result.X, c.result.U, games.spec.dt, c.knots)
    return replace(plan_job, id=f"{plan_job.id}-reselect", warm_start=(X, U),
                   warm_duals=games.shifted_duals(c.result, c.knots))


def elsewhere(a: GameResult, b: GameResult | None, distance: float) -> bool:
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
