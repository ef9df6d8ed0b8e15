"""The games a coordinator step sends to the pool: a sigma-point batch with the plan's games
riding along, or the plan's alone; and the warm starts their solutions give the next step."""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.protocol.solution import SolveStatus
from lucidgames.services.dispatch.report import BatchReport, merge_reports
from lucidgames.services.estimation.estimator import SigmaBatch
from lucidgames.workers import dynamics
from lucidgames.workers.layout import shift_duals

from .state import SigmaWarm

# solve_batch(jobs, deadline=..., urgent=...) -> BatchReport: the pool (a dispatcher) or a
# solver in process; it may be called from two threads at once (the batch solved ahead)
BatchSolver = Callable[..., BatchReport]


def stopped_in_time(r: GameResult) -> bool:
    """A game stopped at its budget with a finite iterate."""
    return (r.status == SolveStatus.TIME_LIMIT.value and r.X is not None and r.U is not None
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
              cold: tuple[GameJob, ...] = (), deadline=None, on_central=None) -> tuple[BatchReport, SigmaWarm]:
        """A sigma-point batch with `extra` and `cold` games riding along: (its report, each sigma
        game's solution shifted `shift` knots as the next step's warm start). shift defaults to
        the batch's gap (a first batch at the current state is followed by one from the same
        state: 0). `on_central(result)` hears of the central game when it goes first."""
        k = int(round(b.gap)) if shift is None else shift
        if b.central_first:
            rep = self._central_first(b, extra, cold, k, deadline, on_central)
        else:
            rep = self.solve(list(b.jobs) + list(extra) + list(cold), deadline)
        res = [rep.results.get(j.id) for j in b.jobs]
        # a game stopped at its budget is no measurement, but where it got to is a better
        # start for the next step's game than a cold one
        done = [i for i, r in enumerate(res) if r is not None and (r.solved or stopped_in_time(r))]
        warm: list = [None] * len(res)  # per sigma index; a failed one starts cold next step
        if done:
            # one shift for all the plans (the dynamics broadcast over leading axes)
            Xs, Us = dynamics.shift_plan(np.stack([res[i].X for i in done]), np.stack([res[i].U for i in done]),
                                         self.spec.dt, k)
            for n, i in enumerate(done):
                warm[i] = ((Xs[n], Us[n]), self.shifted_duals(res[i], k))
        return rep, SigmaWarm(tuple(warm), b.sigma.points)

    def _central_first(self, b: SigmaBatch, extra, cold, k: int, deadline, on_central) -> BatchReport:
        """After a large update no earlier game is near the new sigma points, but the central
        game, solved first, is: the others then start warm from it (about half the work)."""
        first = self.solve([b.jobs[0]], deadline)
        r0 = first.results.get(b.jobs[0].id)
        if on_central is not None:
            on_central(r0)
        if r0 is not None and r0.solved:
            b = b.rewarm(r0)
            extra = tuple(self.from_central(j, r0, k) for j in extra)
        return merge_reports(first, self.solve(list(b.jobs[1:]) + list(extra) + list(cold), deadline))

    def from_central(self, job: GameJob, r0: GameResult, k: int) -> GameJob:
        """The plan's job warm-started from the central game's solution, `k` knots on: it was
        solved at the plan's parameters, from the state before."""
        return replace(job, warm_start=dynamics.shift_plan(r0.X, r0.U, self.spec.dt, k),
                       warm_duals=self.shifted_duals(r0, k))

    def shifted_duals(self, r, k: int = 1):
        """A solution's multipliers shifted k knots, or None if it has none."""
        if r.dual_dynamics is None:
            return None
        return shift_duals(r.dual_dynamics, r.dual_inequality, self.spec.n_knots, k)
