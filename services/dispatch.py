"""Dispatch of games to the worker pool over Zenoh.

Live workers are tracked from their liveliness tokens. Each game goes to the least-loaded
live worker with at most `max_in_flight` games in flight per worker. A game whose get ends
without an answer (the worker died, the query timed out, the reply did not decode) is
re-dispatched after a growing pause, up to `max_attempts` times: just after a worker dies
or appears, gets can end empty for a moment, and retrying at once would spend the attempts
inside that moment. Replies are de-duplicated by game id, since a re-dispatched game can be
answered twice. A refusal (the worker's error reply to a request it cannot decode) fails
that game at once: sending the same bytes elsewhere would fail the same way. Every failed
game is logged with its reason. At the end of a batch a worker
that has run dry gets a copy of a game still queued behind another on a busy worker (a
backup task): the first answer counts, so a batch is not held up by the order games were
handed out in.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field

import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import (REFUSAL_PREFIX, GameJob, GameResult, SolveRequest, decode_solve_reply,
                               encode_solve_request)
from lucidgames.protocol.session import direct_callback

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DispatchOptions:
    # games in flight per worker: with games queued at a worker it starts the next one as
    # it answers the last, instead of a round trip later (2-player loop: 4 measured 7 % more
    # steps per second than 2, 3 measured 4-6 %)
    max_in_flight: int = 4
    query_timeout_s: float = 10.0  # a get with no reply by then is re-dispatched
    max_attempts: int = 8
    retry_pause_s: float = 0.01  # before attempt k+1: retry_pause_s * 2**(k-1), at most retry_pause_max_s
    retry_pause_max_s: float = 0.5
    no_worker_timeout_s: float = 30.0  # fail the remaining games when no worker shows up for this long
    suspect_s: float = 1.0  # a worker that left a get unanswered gets new games only if no other can
    # once nothing is left to send, an idle worker also gets a copy of a game queued behind
    # another on a busy worker; the first answer counts
    backup_tail: bool = True
    # at most this many games in one get: the worker answers each as it is solved, so a
    # request of several saves the per-get costs of both ends and loses no game's answer time
    games_per_request: int = 4

    def __post_init__(self):
        if self.max_in_flight < 1 or self.max_attempts < 1 or self.query_timeout_s <= 0 or self.games_per_request < 1:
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
    backups: int = 0  # copies sent to idle workers at the end of the batch


def merge_reports(a: BatchReport, b: BatchReport) -> BatchReport:
    """One report for two batches sent one after the other (wall times add)."""
    by = dict(a.by_worker)
    for w, n in b.by_worker.items():
        by[w] = by.get(w, 0) + n
    return BatchReport({**a.results, **b.results}, a.games + b.games, a.redispatched + b.redispatched,
                       a.failed + b.failed, a.wall_time_s + b.wall_time_s, by,
                       a.worker_solve_time_s + b.worker_solve_time_s, {**a.round_trip_s, **b.round_trip_s},
                       a.backups + b.backups)


class Dispatcher:
    """Owns a liveliness subscriber on `session`; call `close()` (or use `with`)."""

    def __init__(self, session: zenoh.Session, namespace: str, options: DispatchOptions = DispatchOptions()):
        self.session, self.ns, self.options = session, keys.namespace(namespace), options
        self._lock = threading.Lock()
        self._live: set[str] = set()
        self._changed = threading.Event()
        self._sub = session.liveliness().declare_subscriber(keys.worker_tokens(self.ns), direct_callback(self._on_token),
                                                            history=True)
        self._seq = itertools.count()

    def _on_token(self, sample: zenoh.Sample) -> None:
        wid = keys.worker_of_token(self.ns, str(sample.key_expr))
        if wid is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(wid)
            else:
                self._live.discard(wid)
        self._changed.set()

    def live_workers(self) -> list[str]:
        with self._lock:
            return sorted(self._live)

    def wait_for_workers(self, n: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while len(self.live_workers()) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._changed.wait(min(left, 0.1))
            self._changed.clear()
        return True

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def solve(self, jobs: list[GameJob], batch: str | None = None) -> BatchReport:
        """Solve every job; returns when each has a result or has failed."""
        t0 = time.perf_counter()
        opt = self.options
        batch = batch or uuid.uuid4().hex[:12]
        ids = [j.id for j in jobs]
        if len(set(ids)) != len(ids):
            raise ValueError("dispatch: duplicate game ids in one batch")
        by_id = {j.id: j for j in jobs}
        pending = deque((j.id, 1) for j in jobs)
        events: queue.SimpleQueue = queue.SimpleQueue()
        results: dict[str, GameResult] = {}
        load: dict[str, int] = {}  # games in flight per worker
        # token -> (worker, [(game id, attempt)]) of one get; open: its games it has not answered
        in_flight: dict[int, tuple[str, list[tuple[str, int]]]] = {}
        open_games: dict[int, set[str]] = {}
        sent_at: dict[int, float] = {}
        round_trip: dict[str, float] = {}
        redispatched = 0
        by_worker: dict[str, int] = {}
        suspect_until: dict[str, float] = {}
        last_worker_seen = time.monotonic()

        backed_up: set[str] = set()
        alone: set[str] = set()  # games of a refused request of several: sent one by one from then on
        retry_at: list[tuple[float, str, int]] = []  # (monotonic time, game id, attempt) waiting to go again
        last_error: dict[str, str] = {}

        def fail(gid: str, why: str):
            results.setdefault(gid, GameResult(gid, "error", error=why))

        def out_elsewhere(gid: str) -> bool:
            return any(gid in g for g in open_games.values())

        def send(wid: str, items: list[tuple[str, int]]):
            token = next(self._seq)
            in_flight[token] = (wid, items)
            open_games[token] = {gid for gid, _ in items}
            sent_at[token] = time.perf_counter()
            load[wid] = load.get(wid, 0) + len(items)
            payload = encode_solve_request(SolveRequest(f"{batch}-{token}", tuple(by_id[g] for g, _ in items)))
            handler = direct_callback(
                lambda reply, tk=token: events.put(("reply", tk, reply)),
                lambda tk=token: events.put(("done", tk, None)),
            )
            # every game's reply comes on the worker's one key: Zenoh's default consolidation
            # would keep only the last of them
            self.session.get(keys.worker_solve(self.ns, wid), handler, payload=payload,
                             timeout=opt.query_timeout_s, encoding=zenoh.Encoding("application/msgpack"),
                             consolidation=zenoh.ConsolidationMode.NONE)

        def take(size: int) -> list[tuple[str, int]]:
            items: list[tuple[str, int]] = []
            while pending and len(items) < size:
                gid, attempt = pending[0]
                if gid in results:
                    pending.popleft()
                    continue
                if gid in alone and items:
                    break
                pending.popleft()
                items.append((gid, attempt))
                if gid in alone:
                    break
            return items

        while len(results) < len(jobs):
            now = time.monotonic()
            due = [r for r in retry_at if r[0] <= now]
            if due:
                retry_at[:] = [r for r in retry_at if r[0] > now]
                pending.extendleft((gid, attempt) for _, gid, attempt in reversed(due))
            live = self.live_workers()
            if live:
                last_worker_seen = now
            while pending and live:
                # a worker whose get just ended without a reply is likely dead, and it looks
                # the least loaded until its liveliness token goes: others first, for a while
                trusted = [w for w in live if suspect_until.get(w, 0.0) <= now] or live
                wid = min(trusted, key=lambda w: load.get(w, 0))
                free = opt.max_in_flight - load.get(wid, 0)
                if free <= 0:
                    break
                # the games left shared out over the workers with room, a request each
                room = sum(1 for w in trusted if load.get(w, 0) < opt.max_in_flight)
                items = take(min(opt.games_per_request, free, -(-len(pending) // room)))
                if not items:
                    break
                send(wid, items)
            if opt.backup_tail and live and not retry_at and not any(g not in results for g, _ in pending):
                for idle in [w for w in live if load.get(w, 0) == 0 and suspect_until.get(w, 0.0) <= now]:
                    # the game sent last to a worker with two or more in flight waits behind
                    # another one there; sent to the idle worker too, it may be done sooner
                    queued = None
                    for tk, (wid, items) in in_flight.items():  # in the order sent
                        if wid == idle or load.get(wid, 0) < 2:
                            continue
                        for gid, attempt in items:
                            if gid in open_games[tk] and gid not in results and gid not in backed_up:
                                queued = (gid, attempt)
                    if queued is None:
                        break
                    backed_up.add(queued[0])
                    send(idle, [queued])
            if not live and now - last_worker_seen > opt.no_worker_timeout_s:
                for gid, _ in pending:
                    fail(gid, "no live worker")
                for _, gid, _ in retry_at:
                    fail(gid, f"no live worker (last: {last_error.get(gid, 'no reply')})")
                pending.clear()
                retry_at.clear()
                if not in_flight:
                    break
            wait = 0.05 if not retry_at else min(0.05, max(0.0, min(r[0] for r in retry_at) - time.monotonic()))
            try:
                kind, token, reply = events.get(timeout=wait)
            except queue.Empty:
                continue
            if token not in in_flight:
                continue
            wid, items = in_flight[token]
            still = open_games[token]
            if kind == "reply":
                if reply.ok is not None:
                    try:
                        rep = decode_solve_reply(reply.ok.payload.to_bytes())
                    except DecodeError as exc:
                        for gid in still:
                            last_error[gid] = f"worker {wid} sent an unreadable reply: {exc!r}"
                        continue
                    # a worker answers each game as it is solved, or (older ones) all at once
                    for res in rep.results:
                        if res.id not in still:
                            continue
                        still.discard(res.id)
                        load[wid] = max(0, load.get(wid, 1) - 1)
                        if res.id not in results:
                            results[res.id] = res
                            round_trip[res.id] = time.perf_counter() - sent_at[token]
                            by_worker[wid] = by_worker.get(wid, 0) + 1
                else:
                    why = reply.err.payload.to_bytes().decode(errors="replace")
                    if why.startswith(REFUSAL_PREFIX):
                        if len(items) == 1:
                            fail(items[0][0], f"worker {wid}: {why}")
                        else:
                            # one game the worker cannot take must not fail the others sent with it
                            again = [(g, a) for g, a in items if g in still and g not in results]
                            alone.update(g for g, _ in again)
                            pending.extendleft(reversed(again))
                            load[wid] = max(0, load.get(wid, 0) - len(still))
                            still.clear()
                    else:  # not the worker's own refusal (a timeout, a lost route): worth another try
                        for gid in still:
                            last_error[gid] = f"worker {wid}: {why}"
                continue
            # the get is over
            del in_flight[token]
            del open_games[token]
            load[wid] = max(0, load.get(wid, 0) - len(still))
            for gid, attempt in items:
                if gid not in still:
                    continue
                if gid not in results and not out_elsewhere(gid):
                    suspect_until[wid] = time.monotonic() + opt.suspect_s
                    if attempt < opt.max_attempts:
                        pause = min(opt.retry_pause_max_s, opt.retry_pause_s * 2 ** (attempt - 1))
                        retry_at.append((time.monotonic() + pause, gid, attempt + 1))
                        redispatched += 1
                    else:
                        fail(gid, f"no reply after {attempt} attempts (last: {last_error.get(gid, 'no reply')})")
                elif gid not in results:
                    suspect_until[wid] = time.monotonic() + opt.suspect_s  # a copy is still out elsewhere
        failed = sum(1 for r in results.values() if r.status == "error")
        for r in results.values():
            if r.status == "error":
                log.warning("game %s failed: %s", r.id, r.error)
        solve_s = sum(r.solve_time_s for r in results.values())
        return BatchReport(results, len(jobs), redispatched, failed, time.perf_counter() - t0, by_worker, solve_s, round_trip,
                           len(backed_up))
