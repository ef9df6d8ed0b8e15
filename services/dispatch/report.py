"""What a dispatch batch is given and what it reports: its options and its counters."""

from __future__ import annotations

from dataclasses import dataclass, field

from lucidgames.protocol.messages import GameResult

__all__ = ["MISSED_DEADLINE", "MIN_BUDGET_S", "BatchReport", "DispatchOptions", "merge_reports"]

MISSED_DEADLINE = "missed the step's deadline"  # the error of a game failed at the deadline
MIN_BUDGET_S = 1e-3  # [s] a game sent just before the deadline still gets this long


@dataclass(frozen=True)
class DispatchOptions:
    # games in flight per worker: with a deadline few, so that a late worker's games can go to
    # another; without one more, since a worker iterates them together
    max_in_flight: int = 4
    max_in_flight_unhurried: int = 8
    query_timeout_s: float = 10.0  # a get with no reply by then is re-dispatched
    max_attempts: int = 8
    retry_pause_s: float = 0.01  # before attempt k+1: retry_pause_s * 2**(k-1), at most retry_pause_max_s
    retry_pause_max_s: float = 0.5
    no_worker_timeout_s: float = 30.0  # fail the remaining games when no worker shows up for this long
    suspect_s: float = 1.0  # a worker that left a get unanswered gets new games only if no other can
    # copies of queued games to idle workers at a batch's end: with a deadline a game waits its
    # turn at a worker, without one it is in progress there and a copy only doubles work
    backup_tail: bool = True
    backup_tail_unhurried: bool = False
    # a worker whose answer failed its check (services.dispatch.answers) gets no games for this long
    quarantine_s: float = 30.0
    check_answers: bool = True  # check every answer (services.dispatch.answers) before it is used
    # at most this many games in one get: the worker answers each as it is solved, so a
    # request of several saves the per-get costs of both ends and loses no game's answer time
    games_per_request: int = 4
    # a worker silent this many expected game times is overdue (a game's time is its answer's,
    # the other games it is iterated with included)
    overdue_factor: float = 6.0
    overdue_floor_s: float = 0.02  # and at least this long [s]

    def __post_init__(self):
        if min(self.max_in_flight, self.max_in_flight_unhurried) < 1 or self.max_attempts < 1 or self.query_timeout_s <= 0 or self.games_per_request < 1:
            raise ValueError("DispatchOptions: max_in_flight, max_attempts, query_timeout_s and games_per_request "
                             "must be positive")
        if self.suspect_s < 0 or self.retry_pause_s < 0 or self.retry_pause_max_s < 0:
            raise ValueError("DispatchOptions: suspect_s, retry_pause_s and retry_pause_max_s must be >= 0")


@dataclass(frozen=True)
class BatchReport:
    """Results by game id and the batch's counters."""

    results: dict[str, GameResult]
    games: int
    redispatched: int
    failed: int
    wall_time_s: float
    by_worker: dict[str, int] = field(default_factory=dict)
    worker_solve_time_s: float = 0.0  # sum of the workers' own solve times
    round_trip_s: dict[str, float] = field(default_factory=dict)  # send of the answered attempt -> reply
    backups: int = 0  # copies sent to idle workers at the end of the batch, or away from overdue ones
    rejected: int = 0  # answers that failed their check and were solved again elsewhere
    late: int = 0  # games failed at the step's deadline


def merge_reports(a: BatchReport, b: BatchReport) -> BatchReport:
    """One report for two batches sent one after the other (wall times add)."""
    by = dict(a.by_worker)
    for w, n in b.by_worker.items():
        by[w] = by.get(w, 0) + n
    return BatchReport({**a.results, **b.results}, a.games + b.games, a.redispatched + b.redispatched,
                       a.failed + b.failed, a.wall_time_s + b.wall_time_s, by,
                       a.worker_solve_time_s + b.worker_solve_time_s, {**a.round_trip_s, **b.round_trip_s},
                       a.backups + b.backups, a.rejected + b.rejected, a.late + b.late)
