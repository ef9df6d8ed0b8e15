"""The games of a batch solved here, in process, as a pool of workers would answer them: the
`solve_batch` the coordinator's tests give it."""

from __future__ import annotations

from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.services.dispatch.report import BatchReport
from lucidgames.workers.solver import solve_game


def results_of(jobs: list[GameJob]) -> dict[str, GameResult]:
    """Each job's result by id, solved as a worker solves it."""
    return {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
            for j in jobs}


def solve_in_process(jobs: list[GameJob], deadline=None, urgent: bool = False) -> BatchReport:
    """A batch's report with every game solved here (no deadline or priority applies in process)."""
    res = results_of(jobs)
    return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)
