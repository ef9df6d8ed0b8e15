"""A stateless GNEP worker: a Zenoh queryable at `<ns>/workers/<id>/solve/**`, announced by the
liveliness token `<ns>/workers/<id>/<zid>` (zid: its session's Zenoh id, which every reply
carries) once the queryable exists.

Every request carries all the worker needs (spec, state, parameters, warm start, options);
nothing is kept between requests but the index layouts and QP workspaces of each problem
shape, which change no result (see `workers.qp.QP`). A request that does not decode gets an error
reply naming the problem, and the worker goes on serving. A request may carry several games:
they are iterated together with the other requests' (`workers.lockstep.Lockstep`), the games of a
request that end in one round are answered in one reply at its end, and the query ends after
the last. The worker's time is shared between its requesters, the scenes named in the solve
keys (`workers.shares`). Per requester at most `MAX_SOLVING` games are in progress and
`MAX_QUEUED` requests wait; one more is answered "busy" at once, so that a flood costs its
sender a round trip and the dispatcher sends the game elsewhere, instead of a queue without end.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
import uuid
from typing import Callable

import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import (REFUSAL_PREFIX, GameResult, SolveReply, decode_solve_request,
                                          encode_solve_reply)
from lucidgames.protocol.session import direct_callback

from .shares import Inbox, Shares
from .solver import Lockstep, solve_game


MAX_QUEUED = 8  # requests waiting, per requester; one coordinator has at most DispatchOptions.max_in_flight out
MAX_SOLVING = 16  # games taken in, per requester; its further requests wait in the inbox
# of them iterated at once (DispatchOptions.max_in_flight_unhurried); a deadline's games take
# turns one at a time (workers.lockstep.Lockstep says why)
ITERATED = 8
# players x knots iterated at once: eight games of four players and 21 knots, and one game
# of the largest a request may ask for, so that no round is much longer than an honest one
ITERATED_WORK = ITERATED * 4 * 21


def new_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:24] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def _solve(job) -> GameResult:
    try:
        return GameResult.from_solution(job.id, solve_game(job.problem, job.warm_start, job.options, job.warm_duals))
    except Exception as exc:  # a solver bug must not take the worker down
        return GameResult(job.id, "error", error=f"{type(exc).__name__}: {exc}")


def _read_request(payload: bytes):
    """(the request, None), or (None, the refusal's text) for one that does not decode or asks
    for certificates: they cost a best response per player, several solves' worth, and a reply
    has no room for them (the coordinator checks answers itself; `lucidgames solve` certifies a
    game locally)."""
    try:
        req = decode_solve_request(payload)
    except DecodeError as exc:
        return None, f"{REFUSAL_PREFIX}{exc}"
    except Exception as exc:  # a decoder bug: still a refusal, never a silence
        return None, f"{REFUSAL_PREFIX}could not be read ({type(exc).__name__}: {exc})"
    if any(job.options.certify for job in req.games):
        return None, f"{REFUSAL_PREFIX}certify: workers compute no certificates on request"
    return req, None


def _add(req, pool: Lockstep, answer: Callable[[GameResult], None]) -> None:
    """A request's games into the pool, each answered through `answer` as it ends. A game whose
    group fails in a round (a solver bug) is solved again alone, and one whose warm start does
    not fit is answered with its error, so that each gets its own answer and the others theirs."""
    for job in req.games:
        try:
            pool.add(job.problem, job.warm_start, job.options, job.warm_duals,
                     done=lambda sol, job=job: answer(GameResult.from_solution(job.id, sol)),
                     error=lambda exc, job=job: answer(_solve(job)))
        except Exception as exc:
            answer(GameResult(job.id, "error", error=f"{type(exc).__name__}: {exc}"))


def answer_request(payload: bytes, worker: str, send: Callable[[bytes], None]) -> str | None:
    """Decode a request and `send` one reply per game as each is solved; the refusal's text,
    before anything is sent, for a request that `_read_request` refuses. The request's games
    alone, in lock-step (`serve` also lets the next requests join them)."""
    req, err = _read_request(payload)
    if err is not None:
        return err
    pool = Lockstep()
    _add(req, pool, lambda result: send(encode_solve_reply(SolveReply(req.batch, worker, (result,)))))
    while pool:
        pool.round()
    return None


class _Request:
    """A query being answered: the games that end in one round in one reply, sent after the
    round (`flush`), and the query finalised after the last (the dispatcher's get ends there)."""

    def __init__(self, query, key: str, batch: str, worker: str, games: int, answered: set):
        self.query, self.key, self.batch, self.worker, self.left = query, key, batch, worker, games
        self.answered, self.results = answered, []
        if games == 0:
            query.drop()

    def answer(self, result: GameResult) -> None:
        self.results.append(result)
        self.answered.add(self)

    def flush(self) -> None:
        results, self.results = tuple(self.results), []
        if not results:
            return
        try:
            self.query.reply(self.key, encode_solve_reply(SolveReply(self.batch, self.worker, results)),
                             encoding=zenoh.Encoding("application/msgpack"))
        except Exception as exc:  # the querier may be gone; keep serving the others
            print(f"lucidgames worker {self.worker}: could not answer a query: {exc}", file=sys.stderr, flush=True)
        finally:
            self.left -= len(results)
            if self.left == 0:
                self.query.drop()


def _take(query, worker: str, pool: Lockstep, urgent: Lockstep, answered: set) -> None:
    """A query's games into the pool (an urgent request's into `urgent`), or its refusal sent;
    the requests with answers to send go into `answered`."""
    try:
        req, err = _read_request(query.payload.to_bytes() if query.payload is not None else b"")
    except Exception as exc:
        req, err = None, f"{REFUSAL_PREFIX}could not be read ({type(exc).__name__}: {exc})"
    if err is not None:
        try:
            query.reply_err(err.encode())
        except Exception as exc:
            print(f"lucidgames worker {worker}: could not answer a query: {exc}", file=sys.stderr, flush=True)
        finally:
            query.drop()
        return
    _add(req, urgent if req.urgent else pool,
         _Request(query, str(query.key_expr), req.batch, worker, len(req.games), answered).answer)


def serve(config: zenoh.Config, namespace: str, worker: str | None = None,
          stop: threading.Event | None = None, ready: threading.Event | None = None) -> None:
    """Serve solve requests until `stop` is set or the process is signalled. The games each
    requester has taken in (at most `MAX_SOLVING`) are iterated together, `ITERATED` at a time
    (`ITERATED_WORK` players x knots), and one at a time those with a deadline's budget
    (`workers.lockstep.Lockstep`); a request that arrives meanwhile joins them at the next round.
    Each round goes to the requester that has had the least of the worker's time; its urgent
    games have rounds of their own, before its other games' next round."""
    worker = keys.worker_id(worker or new_worker_id())
    stop = stop or threading.Event()
    with zenoh.open(config) as session:
        key = keys.worker_solve_any(namespace, worker)
        inbox = Inbox(namespace, worker, MAX_QUEUED)
        # a tiny callback: it queues the query, or refuses it without decoding
        queryable = session.declare_queryable(key, direct_callback(inbox.put))
        token = session.liveliness().declare_token(keys.worker_token(namespace, worker, str(session.zid())))
        if ready is not None:
            ready.set()
        shares, answered = Shares(lambda: Lockstep(ITERATED, budgeted_limit=1, work_limit=ITERATED_WORK)), set()
        try:
            while not stop.is_set():
                if not shares and not answered:
                    inbox.wait(0.2)
                for who in inbox.requesters_waiting():
                    share = shares.of(who)
                    while len(share) < MAX_SOLVING and (query := inbox.take(who)) is not None:
                        _take(query, worker, share.pool, share.urgent, answered)
                shares.round()
                while answered:
                    answered.pop().flush()
        finally:
            token.undeclare()
            queryable.undeclare()


def run_worker_process(connect, listen, config_file, namespace: str, exit_with_parent: bool = False,
                       secure: str | None = None, identity: str | None = None, worker_id: str | None = None) -> None:
    """Entry point of one worker process (spawned, never forked after zenoh is opened). With
    exit_with_parent it ends when the process that started it is gone (a pool's worker must
    not outlive its pool, retrying its connection for ever). `secure`: a certificate directory
    (`protocol.secure`), the worker's certificate taken from it: `identity`'s, or the shared one."""
    from lucidgames.protocol.session import make_config

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if exit_with_parent:
        threading.Thread(target=_watch_parent, args=(os.getppid(), stop), daemon=True).start()
    cfg = make_config(connect, listen, config_file, host=False,
                      secure=None if secure is None else (secure, identity or "worker", namespace))
    serve(cfg, namespace, worker_id, stop=stop)


def _watch_parent(parent: int, stop: threading.Event, period_s: float = 0.5, grace_s: float = 3.0) -> None:
    while not stop.wait(period_s):
        if os.getppid() != parent:  # re-parented: the parent died
            stop.set()
            # a session still opening (its router unreachable) never reads `stop`
            time.sleep(grace_s)
            os._exit(0)
