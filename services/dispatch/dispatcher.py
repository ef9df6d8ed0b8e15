"""Dispatch of games to the worker pool over Zenoh: the shell around `services.dispatch.batch`.

Live workers are tracked from their liveliness tokens. A batch's games are sent as the batch's
state machine says; every get's replies and its end come back as events on one queue, decoded
here and fed to the batch. Replies are de-duplicated by game id there, since a re-dispatched game
can be answered twice. Every failed game is logged with its reason.

A worker's token names the Zenoh id of the session that holds it, and an answer counts only if
its replier is that session: a queryable declared on a worker's key by anyone else is ignored
(and its answers counted as rejected). The first session to claim a worker id holds it until
its own token goes; another session's token for the same id, and that token's withdrawal,
change nothing. Who may hold a token at all is the router's access
control (`lucidgames certs`, `--secure`).
"""

from __future__ import annotations

import itertools
import logging
import math
import queue
import random
import threading
import time
import uuid
from collections import deque

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import REFUSAL_PREFIX, SolveRequest, decode_solve_reply, encode_solve_request
from lucidgames.protocol.session import direct_callback

from lucidgames.services.dispatch.answers import CERTIFY_SHARE, TRUST_AFTER, check_answer, moves_far
from lucidgames.services.dispatch.batch import Batch, Send
from lucidgames.services.dispatch.report import BatchReport, DispatchOptions
from lucidgames.services.dispatch.deadline import Deadline

__all__ = ["Dispatcher"]

log = logging.getLogger(__name__)


EXPECTED_WINDOW = 200  # games whose solve times make the expected game time
EXPECTED_QUANTILE = 90  # [%] of those: a game is expected to take at most this long


class Dispatcher:
    """Owns a liveliness subscriber on `session`; call `close()` (or use `with`). `requester`:
    the scene whose games it sends, the name a worker shares its time by (a secured router lets
    a scene's coordinator certificate send only its own scene's)."""

    def __init__(self, session: zenoh.Session, namespace: str, options: DispatchOptions = DispatchOptions(),
                 requester: str = keys.DEFAULT_SCENE):
        self.session, self.ns, self.options = session, keys.namespace(namespace), options
        self.requester = keys.requester_name(requester)  # refused here, not at the first game
        # Zenoh's callbacks and every thread that calls `solve` share this: _lock guards _claims,
        # _book all the batches keep of the workers (docs/design.md, threads).
        self._lock = threading.Lock()
        self._book = threading.Lock()
        # worker id -> the Zenoh ids of the sessions whose tokens claim it, the holder first
        self._claims: dict[str, list[str]] = {}
        self._changed = threading.Event()
        self._sub = session.liveliness().declare_subscriber(keys.worker_tokens(self.ns), direct_callback(self._on_token),
                                                            history=True)
        self._seq = itertools.count()
        self._quarantined: dict[str, float] = {}  # session (Zenoh id) -> until when (monotonic [s])
        # identity (`keys.worker_identity`, a per-worker certificate's name) -> until when: a
        # new session on that certificate is as suspect, whatever id it takes
        self._quarantined_ids: dict[str, float] = {}
        self.check = check_answer if options.check_answers else None
        self._good_answers: dict[str, int] = {}  # per session, answers that passed a certificate
        self._sample = random.SystemRandom()  # which answers are certified: nothing a worker can predict
        self._solve_times: deque[float] = deque(maxlen=EXPECTED_WINDOW)  # of the last games solved [s]
        # worker -> when it was found holding games past their expected time or a deadline; it is
        # suspect until it answers after that (monotonic [s])
        self._overdue: dict[str, float] = {}
        self._last_answer: dict[str, float] = {}

    def _on_token(self, sample: zenoh.Sample) -> None:
        found = keys.worker_of_token(self.ns, str(sample.key_expr))
        if found is None:
            return
        wid, zid = found
        with self._lock:
            claims = self._claims.setdefault(wid, [])
            if sample.kind == zenoh.SampleKind.PUT:
                if zid not in claims:
                    claims.append(zid)
                if claims[0] != zid:
                    log.warning("worker id %s claimed by a second session %s: ignored while %s holds it", wid, zid,
                                claims[0])
            elif zid in claims:
                claims.remove(zid)
            if not claims:
                del self._claims[wid]
        self._changed.set()

    def live_workers(self) -> list[str]:
        with self._lock:
            return sorted(self._claims)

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

    def solve(self, jobs: list, batch: str | None = None, deadline: float | Deadline | None = None,
              urgent: bool = False) -> BatchReport:
        """Solve every job (a list of GameJob); returns when each has a result or has failed,
        at the latest at `deadline` (time.monotonic() [s], or a `Deadline` that may move), when
        what has not come fails. Urgent games are served before the workers' others. Batches
        may run in several threads at once (the coordinator's plan beside the estimator's games)."""
        movable = deadline if isinstance(deadline, Deadline) else None
        t0 = time.perf_counter()
        with self._book:
            now = time.monotonic()
            self._quarantined = {z: t for z, t in self._quarantined.items() if t > now}
            self._quarantined_ids = {i: t for i, t in self._quarantined_ids.items() if t > now}
            with self._lock:
                sessions = {w: c[0] for w, c in self._claims.items()}
            # quarantine follows the session and the identity: a new id either claims is as suspect
            suspects = {}
            for w, z in sessions.items():
                until = max(self._quarantined.get(z, 0.0), self._quarantined_ids.get(keys.worker_identity(w), 0.0))
                if until > now:
                    suspects[w] = until
            for w, since in list(self._overdue.items()):
                if self._last_answer.get(w, -math.inf) > since:
                    del self._overdue[w]
                else:  # the longer it has been silent, the longer it stays behind the others
                    suspects[w] = max(suspects.get(w, 0.0), now + self.options.suspect_s + (now - since))
            expected = self.expected_game_s()
        b = Batch(jobs, self.options, batch or uuid.uuid4().hex[:12], now, self._seq, suspects,
                  movable.at if movable is not None else deadline, expected)
        events: queue.SimpleQueue = queue.SimpleQueue()
        unwatch = movable.watch(lambda: events.put(("wake", -1, None))) if movable is not None else None
        try:
            self._run(b, movable, events, urgent)
        finally:
            if unwatch is not None:
                unwatch()
        for r in b.results.values():
            if r.status == "error":
                log.warning("game %s failed: %s", r.id, r.error)
        b.close(time.monotonic(), time.perf_counter())
        with self._book:
            for w, until in b.quarantined.items():
                log.warning("worker %s gets no new games for %.1f s: %s", w, until - time.monotonic(),
                            b.why_quarantined[w])
                z, ident = self._session_of(w), keys.worker_identity(w)
                self._quarantined[z] = max(until, self._quarantined.get(z, 0.0))
                if w in b.lied:  # a slow worker is not its identity's other processes' fault
                    self._quarantined_ids[ident] = max(until, self._quarantined_ids.get(ident, 0.0))
            for w, since in b.overdue.items():
                self._overdue[w] = since
            self._solve_times.extend(r.solve_time_s for r in b.results.values() if r.solved)
        return b.report(time.perf_counter() - t0)

    def _run(self, b: Batch, movable: Deadline | None, events: queue.SimpleQueue, urgent: bool) -> None:
        """The batch's state machine fed with its events until it is done."""
        while not b.done:
            if movable is not None:
                b.deadline = movable.at
            for send in b.poll(self.live_workers(), time.monotonic(), time.perf_counter()):
                self._send(send, events, urgent)
            if b.done:
                break
            try:
                kind, token, reply = events.get(timeout=b.wait_s(time.monotonic()))
            except queue.Empty:
                continue
            self._deliver(b, kind, token, reply, urgent)

    def expected_game_s(self) -> float | None:
        """What a game is expected to take on a worker [s], from the last games solved; None
        until enough have been."""
        if len(self._solve_times) < EXPECTED_WINDOW // 10:
            return None
        return float(np.percentile(self._solve_times, EXPECTED_QUANTILE))

    def _heard(self, worker: str) -> None:
        self._last_answer[worker] = time.monotonic()  # one dict store: no lock on the network thread

    def _send(self, send: Send, events: queue.SimpleQueue, urgent: bool = False) -> None:
        payload = encode_solve_request(SolveRequest(send.request_id, send.jobs, urgent))
        def on_reply(reply, tk=send.token, w=send.worker):
            if reply.ok is not None and self._holds(w, reply):
                self._heard(w)
            events.put(("reply", tk, reply))

        handler = direct_callback(on_reply,
                                  lambda tk=send.token: events.put(("done", tk, None)))
        # every game's reply comes on the worker's one key: Zenoh's default consolidation
        # would keep only the last of them
        self.session.get(keys.worker_solve(self.ns, send.worker, self.requester), handler, payload=payload,
                         timeout=self.options.query_timeout_s, encoding=zenoh.Encoding("application/msgpack"),
                         consolidation=zenoh.ConsolidationMode.NONE)

    def _deliver(self, b: Batch, kind: str, token: int, reply, urgent: bool = False) -> None:
        if kind == "wake":  # the deadline moved: the next poll reads it
            return
        if kind == "done":
            b.on_done(token, time.monotonic())
            return
        if not self._from_holder(b, token, reply):
            b.on_foreign(token)
        elif reply.ok is not None:
            try:
                rep = decode_solve_reply(reply.ok.payload.to_bytes())
            except DecodeError as exc:
                b.on_unreadable(token, exc, time.monotonic())
                return
            b.on_results(token, self._checked(b, token, rep.results, urgent), time.perf_counter())
        else:
            why = reply.err.payload.to_bytes().decode(errors="replace")
            (b.on_refused if why.startswith(REFUSAL_PREFIX) else b.on_error)(token, why)

    def _from_holder(self, b: Batch, token: int, reply) -> bool:
        """Whether the reply comes from the session that holds the token of the worker asked."""
        req = b.requests.get(token)
        return True if req is None else self._holds(req.worker, reply)  # over: the batch ignores it

    def _session_of(self, worker: str) -> str:
        """The Zenoh id of the session holding `worker` (the id itself once it is gone)."""
        with self._lock:
            return self._claims[worker][0] if worker in self._claims else worker

    def _holds(self, worker: str, reply) -> bool:
        with self._lock:
            zid = self._claims[worker][0] if worker in self._claims else None
        try:
            replier = str(reply.replier_id.zid)
        except AttributeError:  # no replier id
            return False
        return zid is not None and replier == zid

    def _checked(self, b: Batch, token: int, results, urgent: bool = False) -> list:
        """The answers that pass their check; the others are rejected in the batch. A solved
        answer is certified when its worker is not trusted yet, when it is urgent (a plan the
        robot waits for) or would move its game's prediction far from the warm start
        (`moves_far`), and otherwise at random, from the system's entropy."""
        if self.check is None:
            return list(results)
        worker = self._session_of(b.requests[token].worker) if token in b.requests else "?"
        good = []
        for r in results:
            if r.id not in b.jobs:
                continue
            with self._book:  # the trust count is shared by the batches of every thread
                trusted = self._good_answers.get(worker, 0) >= TRUST_AFTER
            certify = r.solved and (not trusted or urgent or moves_far(b.jobs[r.id], r)
                                    or self._sample.random() < CERTIFY_SHARE)
            why = self.check(b.jobs[r.id], r, certify)
            with self._book:
                self._good_answers[worker] = 0 if why is not None else self._good_answers.get(worker, 0) + certify
            if why is not None:
                b.on_rejected(token, r.id, why, time.monotonic())
                continue
            good.append(r)
        return good
