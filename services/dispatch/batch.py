"""One dispatch batch as a pure state machine: events in, the requests to send out.

A game moves queued -> in flight (a request to one worker, attempt k) -> done, or back to
queued after a pause when its request ended without its answer, or to failed. The Zenoh shell
(`services.dispatch.dispatcher.Dispatcher`) performs the sends and feeds back what came of them:
`on_results`, `on_unreadable`, `on_refused`, `on_error`, `on_done`. Nothing here touches the
network or a clock of its own, so every transition can be tested with made-up events.

The policies, in the order `poll` applies them:
- a game whose pause is over is queued again, at the front;
- the queued games are shared out over the live workers, least loaded first, at most
  `max_in_flight` in flight per worker (`max_in_flight_unhurried` without a deadline) and
  `games_per_request` in one request; a worker that left a request unanswered is suspect for
  `suspect_s` and gets games only if no other can;
- with `backup_tail` (`backup_tail_unhurried` without a deadline), once nothing is left to
  send, an idle worker gets a copy of a game still queued behind another on a busy worker (a
  backup): the first answer counts;
- a worker with games in flight that has answered nothing for `overdue_factor` times the games'
  expected time (measured online by the dispatcher; at least `overdue_floor_s`) is overdue: it is
  suspect and its open games are copied to the other workers, so a hung worker costs a few game
  times, not a liveliness lease or a query timeout;
- with no live worker for `no_worker_timeout_s`, the games not in flight fail.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, replace

from lucidgames.protocol.messages import GameJob, GameResult

from .report import MISSED_DEADLINE, MIN_BUDGET_S, BatchReport, DispatchOptions

Item = tuple[str, int]  # (game id, attempt)
@dataclass(frozen=True)
class Send:
    """A request to make: `jobs` to `worker`, its replies and end reported under `token`."""

    token: int
    worker: str
    request_id: str
    jobs: tuple[GameJob, ...]


@dataclass
class _Request:
    worker: str
    items: list[Item]
    open: set[str]  # its games the worker has not answered yet
    sent_at: float  # [s] on the caller's performance clock


class Batch:
    """The games of one batch and where each of them is. `now` arguments are monotonic
    seconds; `perf` ones the performance clock used for round trips."""

    def __init__(self, jobs: list[GameJob], options: DispatchOptions, name: str, now: float,
                 tokens: itertools.count | None = None, quarantined: dict[str, float] | None = None,
                 deadline: float | None = None, expected_game_s: float | None = None):
        ids = [j.id for j in jobs]
        if len(set(ids)) != len(ids):
            raise ValueError("dispatch: duplicate game ids in one batch")
        self.options, self.name = options, name
        self.jobs = {j.id: j for j in jobs}
        self._tokens = tokens if tokens is not None else itertools.count()
        self.pending: deque[Item] = deque((j.id, 1) for j in jobs)
        self.retry_at: list[tuple[float, str, int]] = []  # (when, game id, attempt) waiting to go again
        self.results: dict[str, GameResult] = {}
        self.requests: dict[int, _Request] = {}  # in flight, by token, in the order sent
        self.load: dict[str, int] = {}  # games in flight per worker
        # worker -> until when it gets games only if no other can (quarantined ones from the start)
        self.suspect_until: dict[str, float] = dict(quarantined or {})
        self.quarantined: dict[str, float] = {}  # workers this batch caught answering wrong, or late
        self.why_quarantined: dict[str, str] = {}
        self.lied: set[str] = set()  # of those, the ones whose answers were wrong, not late
        self.rejected = 0
        self.deadline = deadline  # monotonic [s]: what has not come by then fails
        self.late = 0  # games failed at the deadline
        self.last_error: dict[str, str] = {}
        self.backed_up: set[str] = set()
        self.alone: set[str] = set()  # games of a refused request of several: sent one by one from then on
        self.round_trip: dict[str, float] = {}
        self.by_worker: dict[str, int] = {}
        self.redispatched = 0
        self.last_worker_seen = now
        self.expected_game_s = expected_game_s  # None: not known yet, nothing is overdue
        hurried = deadline is not None
        self.cap = options.max_in_flight if hurried else options.max_in_flight_unhurried  # per worker
        self.backups = options.backup_tail if hurried else options.backup_tail_unhurried
        # worker -> when (monotonic [s]) it was found holding games past their expected time or
        # the deadline
        self.overdue: dict[str, float] = {}
        self.copied: set[str] = set()  # games copied away from an overdue worker
        self.heard_at: dict[str, float] = {}  # per worker: its last answer, or its first game sent since

    @property
    def done(self) -> bool:
        return len(self.results) == len(self.jobs)

    # --- what to send
    def poll(self, live: list[str], now: float, perf: float) -> list[Send]:
        """The requests to make now, given the live workers."""
        if self.deadline is not None and now >= self.deadline:
            self._miss_deadline(now)
            return []
        self._requeue_due(now)
        if live:
            self.last_worker_seen = now
        sends = self._copy_overdue(live, now, perf) + self._share_out(live, now, perf)
        if self.backups and live and not self.retry_at and all(g in self.results for g, _ in self.pending):
            sends += self._backups(live, now, perf)
        if not live and now - self.last_worker_seen > self.options.no_worker_timeout_s:
            self._fail_unsent()
        return sends

    def wait_s(self, now: float) -> float:
        """How long the caller may wait for the next event before polling again [s]."""
        wait = 0.05
        if self.retry_at:
            wait = min(wait, max(0.0, min(r[0] for r in self.retry_at) - now))
        if self.deadline is not None:
            wait = min(wait, max(0.0, self.deadline - now))
        if self.expected_game_s is not None:  # look for overdue workers a few times a wait
            wait = min(wait, max(0.002, 0.25 * self._overdue_after_s()))
        return wait

    def _overdue_after_s(self) -> float:
        """How long a worker with games may be silent before it is overdue [s]."""
        return max(self.options.overdue_floor_s, self.options.overdue_factor * self.expected_game_s)

    def _miss_deadline(self, now: float) -> None:
        """Every game without an answer fails; the workers that hold one are suspect (a worker
        that hangs costs one deadline, not a lease or a query timeout)."""
        for req in self.requests.values():
            if any(g not in self.results for g in req.open):
                self.suspect_until[req.worker] = now + self.options.suspect_s
                self.quarantined.setdefault(req.worker, now + self.options.suspect_s)
                self.why_quarantined.setdefault(req.worker, "it held games past the step's deadline")
                self.overdue.setdefault(req.worker, now)
        for gid in self.jobs:
            if gid not in self.results:
                self.late += 1
                self._fail(gid, MISSED_DEADLINE)
        self.pending.clear()
        self.retry_at.clear()

    def _requeue_due(self, now: float) -> None:
        due = [r for r in self.retry_at if r[0] <= now]
        if due:
            self.retry_at = [r for r in self.retry_at if r[0] > now]
            self.pending.extendleft((gid, attempt) for _, gid, attempt in reversed(due))

    def _share_out(self, live: list[str], now: float, perf: float) -> list[Send]:
        opt, load, sends = self.options, self.load, []
        while self.pending and live:
            # a worker whose get just ended without a reply is likely dead, and it looks the
            # least loaded until its liveliness token goes: others first, for a while
            trusted = [w for w in live if self.suspect_until.get(w, 0.0) <= now] or self._least_suspect(live)
            wid = min(trusted, key=lambda w: load.get(w, 0))
            free = self.cap - load.get(wid, 0)
            if free <= 0:
                break
            # the games left shared out over the workers with room, a request each
            room = sum(1 for w in trusted if load.get(w, 0) < self.cap)
            items = self._take(min(opt.games_per_request, free, -(-len(self.pending) // room)))
            if not items:
                break
            sends.append(self._send(wid, items, now, perf))
        return sends

    def _least_suspect(self, live: list[str]) -> list[str]:
        """When every live worker is suspect: those whose suspicion ends first (a worker silent
        for long is suspect for longer than one that just missed a game)."""
        first = min(self.suspect_until.get(w, 0.0) for w in live)
        return [w for w in live if self.suspect_until.get(w, 0.0) <= first]

    def _take(self, size: int) -> list[Item]:
        items: list[Item] = []
        while self.pending and len(items) < size:
            gid, attempt = self.pending[0]
            if gid in self.results:
                self.pending.popleft()
                continue
            if gid in self.alone and items:
                break
            self.pending.popleft()
            items.append((gid, attempt))
            if gid in self.alone:
                break
        return items

    def _backups(self, live: list[str], now: float, perf: float) -> list[Send]:
        sends = []
        for idle in [w for w in live if self.load.get(w, 0) == 0 and self.suspect_until.get(w, 0.0) <= now]:
            queued = self._last_queued_elsewhere(idle)
            if queued is None:
                break
            self.backed_up.add(queued[0])
            sends.append(self._send(idle, [queued], now, perf))
        return sends

    def _copy_overdue(self, live: list[str], now: float, perf: float) -> list[Send]:
        """Copies of the open games of every overdue worker to the least loaded other worker
        with room; the overdue worker is suspect from now."""
        if self.expected_game_s is None:
            return []
        opt, wait = self.options, self._overdue_after_s()
        sends = []
        for req in list(self.requests.values()):
            todo = [(g, a) for g, a in req.items if g in req.open and g not in self.results and g not in self.copied]
            if not todo or perf - self.heard_at.get(req.worker, perf) < wait:
                continue
            self.overdue.setdefault(req.worker, now)
            self.suspect_until[req.worker] = max(self.suspect_until.get(req.worker, 0.0), now + opt.suspect_s)
            others = [w for w in live if w != req.worker and self.suspect_until.get(w, 0.0) <= now
                      and self.load.get(w, 0) < self.cap]
            if not others:
                continue
            target = min(others, key=lambda w: self.load.get(w, 0))
            items = todo[:min(self.cap - self.load.get(target, 0), opt.games_per_request)]
            self.copied.update(g for g, _ in items)
            sends.append(self._send(target, items, now, perf))
        return sends

    def _last_queued_elsewhere(self, idle: str) -> Item | None:
        """The game sent last to a worker with two or more in flight: it waits behind another
        one there, and sent to the idle worker too it may be done sooner."""
        queued = None
        for req in self.requests.values():
            if req.worker == idle or self.load.get(req.worker, 0) < 2:
                continue
            for gid, attempt in req.items:
                if gid in req.open and gid not in self.results and gid not in self.backed_up:
                    queued = (gid, attempt)
        return queued

    def _send(self, wid: str, items: list[Item], now: float, perf: float) -> Send:
        token = next(self._tokens)
        if self.load.get(wid, 0) == 0:
            self.heard_at[wid] = perf  # its clock starts when it has something to answer
        self.requests[token] = _Request(wid, items, {gid for gid, _ in items}, perf)
        self.load[wid] = self.load.get(wid, 0) + len(items)
        return Send(token, wid, f"{self.name}-{token}", tuple(self._budgeted(self.jobs[g], now) for g, _ in items))

    def _budgeted(self, job: GameJob, now: float) -> GameJob:
        """The job with a wall-time budget that ends at the deadline: the worker stops there and
        answers what it has, instead of solving on for nobody."""
        if self.deadline is None or self.deadline - now >= job.options.time_limit_s:
            return job
        return replace(job, options=replace(job.options, time_limit_s=max(MIN_BUDGET_S, self.deadline - now)))

    def _fail_unsent(self) -> None:
        for gid, _ in self.pending:
            self._fail(gid, "no live worker")
        for _, gid, _ in self.retry_at:
            self._fail(gid, f"no live worker (last: {self.last_error.get(gid, 'no reply')})")
        self.pending.clear()
        self.retry_at.clear()

    def _fail(self, gid: str, why: str) -> None:
        self.results.setdefault(gid, GameResult(gid, "error", error=why))

    # --- what came of a send
    def on_results(self, token: int, results, perf: float) -> None:
        """A reply with answers (a worker answers each game as it is solved, or all at once)."""
        req = self.requests.get(token)
        if req is None:
            return
        for res in results:
            if res.id not in req.open:
                continue
            req.open.discard(res.id)
            self.heard_at[req.worker] = perf
            self.load[req.worker] = max(0, self.load.get(req.worker, 1) - 1)
            if res.id not in self.results:
                self.results[res.id] = res
                self.round_trip[res.id] = perf - req.sent_at
                self.by_worker[req.worker] = self.by_worker.get(req.worker, 0) + 1

    def on_unreadable(self, token: int, error: Exception, now: float = 0.0) -> None:
        """A reply that does not decode is a bad answer: counted as rejected, its worker
        quarantined, its games sent again."""
        if token in self.requests:
            self.rejected += 1
        self.on_error(token, f"sent an unreadable reply: {error!r}")
        self._quarantine(token, now)

    def on_rejected(self, token: int, gid: str, why: str, now: float) -> None:
        """An answer that failed its check: the game stays unanswered (it goes again when the
        get ends) and the worker is quarantined."""
        req = self.requests.get(token)
        if req is None or gid not in req.open:
            return
        self.rejected += 1
        self.last_error[gid] = f"worker {req.worker}: answer rejected: {why}"
        self._quarantine(token, now, f"an answer failed its check: {why}")

    def _quarantine(self, token: int, now: float, why: str = "its reply could not be read") -> None:
        req = self.requests.get(token)
        if req is not None:
            until = now + self.options.quarantine_s
            self.quarantined[req.worker] = until
            self.why_quarantined[req.worker] = why
            self.lied.add(req.worker)
            self.suspect_until[req.worker] = max(until, self.suspect_until.get(req.worker, 0.0))

    def on_foreign(self, token: int) -> None:
        """A reply from a session other than the one holding the worker's token: ignored and
        counted with the rejected answers; the worker asked is not to blame."""
        if token in self.requests:
            self.rejected += 1

    def on_refused(self, token: int, why: str) -> None:
        """The worker's own refusal of a request it cannot decode: the same bytes would fail
        anywhere. A game sent alone fails; the games of a request of several go again one by
        one, so that only the one that cannot be taken fails."""
        req = self.requests.get(token)
        if req is None:
            return
        if len(req.items) == 1:
            self._fail(req.items[0][0], f"worker {req.worker}: {why}")
            return
        again = [(g, a) for g, a in req.items if g in req.open and g not in self.results]
        self.alone.update(g for g, _ in again)
        self.pending.extendleft(reversed(again))
        self.load[req.worker] = max(0, self.load.get(req.worker, 0) - len(req.open))
        req.open.clear()

    def on_error(self, token: int, why: str) -> None:
        """An error reply not of the worker's judgement (a timeout, a lost route): worth another try."""
        req = self.requests.get(token)
        if req is not None:
            for gid in req.open:
                self.last_error[gid] = f"worker {req.worker}: {why}"

    def on_done(self, token: int, now: float) -> None:
        """The get is over: its unanswered games go again after a pause, or fail."""
        req = self.requests.pop(token, None)
        if req is None:
            return
        opt = self.options
        self.load[req.worker] = max(0, self.load.get(req.worker, 0) - len(req.open))
        for gid, attempt in req.items:
            if gid not in req.open or gid in self.results:
                continue
            self.suspect_until[req.worker] = now + opt.suspect_s
            if any(gid in r.open for r in self.requests.values()):
                continue  # a copy is still out elsewhere
            if attempt < opt.max_attempts:
                pause = min(opt.retry_pause_max_s, opt.retry_pause_s * 2 ** (attempt - 1))
                self.retry_at.append((now + pause, gid, attempt + 1))
                self.redispatched += 1
            else:
                self._fail(gid, f"no reply after {attempt} attempts (last: {self.last_error.get(gid, 'no reply')})")

    def close(self, now: float, perf: float) -> None:
        """At the batch's end: a worker still holding games answered elsewhere, silent for at
        least `overdue_floor_s`, is overdue too (the first answer won; it has not given its own)."""
        for req in self.requests.values():
            if req.open and perf - self.heard_at.get(req.worker, perf) >= self.options.overdue_floor_s:
                self.overdue.setdefault(req.worker, now)

    def report(self, wall_time_s: float) -> BatchReport:
        failed = sum(1 for r in self.results.values() if r.status == "error")
        solve_s = sum(r.solve_time_s for r in self.results.values())
        return BatchReport(self.results, len(self.jobs), self.redispatched, failed, wall_time_s, self.by_worker,
                           solve_s, self.round_trip, len(self.backed_up) + len(self.copied), self.rejected, self.late)
