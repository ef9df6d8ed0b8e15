"""A stateless GNEP worker: a Zenoh queryable at `<ns>/workers/<id>/solve`, announced by the
liveliness token `<ns>/workers/<id>/<zid>` (zid: its session's Zenoh id, which every reply
carries) once the queryable exists.

Every request carries all the worker needs (spec, state, parameters, warm start, options);
nothing is kept between requests but the index layouts and QP workspaces of each problem
shape, which change no result (see `workers.sqp._QP`). A request that does not decode gets an error
reply naming the problem, and the worker goes on serving. A request may carry several games:
they are solved together (`workers.sqp.solve_games`), each gets its own reply as soon as it
ends, and the query ends after the last. At most
`MAX_QUEUED` requests wait; one more is answered "busy" at once, so that a flood costs its sender
a round trip and the dispatcher sends the game elsewhere, instead of a queue without end.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import sys
import threading
import uuid
from typing import Callable

import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import (BUSY_PREFIX, REFUSAL_PREFIX, GameResult, SolveReply, decode_solve_request,
                                          encode_solve_reply, oversized_request)
from lucidgames.protocol.session import direct_callback

from .sqp import solve_game, solve_games


MAX_QUEUED = 8  # requests waiting; one coordinator has at most DispatchOptions.max_in_flight out


class _Inbox:
    """The queries waiting to be served, at most `limit`; the others are answered busy on the
    network thread that brought them (a reply and a drop: no solve, no decode)."""

    def __init__(self, limit: int = MAX_QUEUED):
        self.limit = limit
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._waiting = 0

    def put(self, query) -> None:
        too_big = oversized_request(len(query.payload) if query.payload is not None else 0)
        if too_big:  # refused before a copy of it is made, or it waits in the queue
            self._refuse(query, REFUSAL_PREFIX + too_big)
            return
        with self._lock:
            full = self._waiting >= self.limit
            self._waiting += not full
        if not full:
            self._queue.put(query)
            return
        self._refuse(query, f"{BUSY_PREFIX}{self.limit} requests queued")

    @staticmethod
    def _refuse(query, why: str) -> None:
        try:
            query.reply_err(why.encode())
        finally:
            query.drop()

    def get(self, timeout: float):
        query = self._queue.get(timeout=timeout)
        with self._lock:
            self._waiting -= 1
        return query


def new_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:24] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def _solve(job) -> GameResult:
    try:
        return GameResult.from_solution(job.id, solve_game(job.problem, job.warm_start, job.options, job.warm_duals))
    except Exception as exc:  # a solver bug must not take the worker down
        return GameResult(job.id, "error", error=f"{type(exc).__name__}: {exc}")


def answer_request(payload: bytes, worker: str, send: Callable[[bytes], None]) -> str | None:
    """Decode a request and `send` one reply per game as each is solved (the dispatcher
    hears of each game as early as it can); the error text of a request that does not
    decode, before anything is sent. A request for certificates is refused: they cost a
    best response per player, several solves' worth, and a reply has no room for them (the
    coordinator checks answers itself; `lucidgames solve` certifies a game locally)."""
    try:
        req = decode_solve_request(payload)
    except DecodeError as exc:
        return f"{REFUSAL_PREFIX}{exc}"
    except Exception as exc:  # a decoder bug: still a refusal, never a silence
        return f"{REFUSAL_PREFIX}could not be read ({type(exc).__name__}: {exc})"
    if any(job.options.certify for job in req.games):
        return f"{REFUSAL_PREFIX}certify: workers compute no certificates on request"
    sent: set[int] = set()

    def solved(i: int, solution) -> None:
        sent.add(i)
        send(encode_solve_reply(SolveReply(req.batch, worker, (GameResult.from_solution(req.games[i].id, solution),))))

    jobs = req.games
    try:
        solve_games([j.problem for j in jobs], [j.warm_start for j in jobs], [j.options for j in jobs],
                    [j.warm_duals for j in jobs], on_solved=solved)
    except Exception:
        # one bad game (a warm start of the wrong shape, a solver bug) must not cost the others
        # their answers: those not yet answered are solved one by one, each with its own error
        for i, job in enumerate(jobs):
            if i not in sent:
                send(encode_solve_reply(SolveReply(req.batch, worker, (_solve(job),))))
    return None


def serve(config: zenoh.Config, namespace: str, worker: str | None = None,
          stop: threading.Event | None = None, ready: threading.Event | None = None) -> None:
    """Serve solve requests until `stop` is set or the process is signalled."""
    worker = keys.worker_id(worker or new_worker_id())
    stop = stop or threading.Event()
    with zenoh.open(config) as session:
        key = keys.worker_solve(namespace, worker)
        inbox = _Inbox()
        # a tiny callback: it queues the query, or refuses it without decoding
        queryable = session.declare_queryable(key, direct_callback(inbox.put))
        token = session.liveliness().declare_token(keys.worker_token(namespace, worker, str(session.zid())))
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set():
                try:
                    query = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    payload = query.payload.to_bytes() if query.payload is not None else b""
                    err = answer_request(payload, worker,
                                         lambda r: query.reply(key, r, encoding=zenoh.Encoding("application/msgpack")))
                    if err is not None:
                        query.reply_err(err.encode())
                except Exception as exc:  # the querier may be gone; keep serving the others
                    print(f"lucidgames worker {worker}: could not answer a query: {exc}", file=sys.stderr, flush=True)
                finally:
                    query.drop()
        finally:
            token.undeclare()
            queryable.undeclare()


def run_worker_process(connect, listen, config_file, namespace: str, exit_with_parent: bool = False,
                       secure: str | None = None) -> None:
    """Entry point of one worker process (spawned, never forked after zenoh is opened). With
    exit_with_parent it ends when the process that started it is gone (a pool's worker must
    not outlive its pool, retrying its connection for ever). `secure`: a certificate directory
    (`protocol.secure`), the worker's role taken from it."""
    from lucidgames.protocol.session import make_config

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if exit_with_parent:
        threading.Thread(target=_watch_parent, args=(os.getppid(), stop), daemon=True).start()
    cfg = make_config(connect, listen, config_file, host=False,
                      secure=None if secure is None else (secure, "worker", namespace))
    serve(cfg, namespace, stop=stop)


def _watch_parent(parent: int, stop: threading.Event, period_s: float = 0.5) -> None:
    while not stop.wait(period_s):
        if os.getppid() != parent:  # re-parented: the parent died
            stop.set()
