"""Faults a pool meets in the field, made real for `lucidgames bench step --fault` and the tests:
a worker stopped mid-episode (SIGSTOP, never resumed), a token holder that takes games and never
answers, a queryable on a real worker's key with no token (a rogue), and token holders that
answer at once with dynamically consistent non-equilibria or with NaN."""

from __future__ import annotations

import os
import queue
import signal
import threading

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.messages import GameResult, SolveReply, decode_solve_request, encode_solve_reply
from lucidgames.protocol.session import make_config
from lucidgames.workers.layout import layout_of
from lucidgames.workers.solver import initial_guess

FAULTS = ("none", "hang-worker", "silent-holder", "rogue", "rolled-out", "nan")


def impostor_results(payload: bytes, nan: bool = False) -> tuple[GameResult, ...]:
    """Every game of a request "solved" with zero controls rolled out from x0 (consistent with
    the dynamics, no equilibrium), or with NaN states."""
    out = []
    for job in decode_solve_request(payload).games:
        X, U = initial_guess(job.problem)
        if nan:
            X = np.full_like(X, np.nan)
        L = layout_of(job.problem)
        out.append(GameResult(job.id, "solved", X, U, dual_dynamics=np.zeros((L.M, L.N - 1, 4)),
                              dual_inequality=np.zeros(L.nin)))
    return tuple(out)


class FakeWorker:
    """A session of its own, connected to `connect`, acting out one of the FAULTS on `ns`:
    silent-holder, rolled-out and nan hold a worker token of their own; rogue declares a
    queryable on the key of the real worker `target` and holds no token. Close it."""

    def __init__(self, fault: str, connect: list[str], ns: str, target: str | None = None):
        if fault not in ("silent-holder", "rogue", "rolled-out", "nan"):
            raise ValueError(f"FakeWorker: no fake for fault {fault!r}")
        if fault == "rogue" and not target:
            raise ValueError("FakeWorker: a rogue needs the id of the worker it poses as")
        self.fault, self.asked, self._held = fault, 0, []
        self.session = zenoh.open(make_config(connect=connect))
        wid = target if fault == "rogue" else f"fake-{os.getpid()}"
        self.key = keys.worker_solve_any(ns, wid)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._qbl = self.session.declare_queryable(self.key, self._inbox.put)
        self._token = None if fault == "rogue" else self.session.liveliness().declare_token(
            keys.worker_token(ns, wid, str(self.session.zid())))
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                q = self._inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            self.asked += 1
            if self.fault == "silent-holder":
                self._held.append(q)  # taken, never answered, never dropped: the querier waits
                continue
            try:
                results = impostor_results(q.payload.to_bytes(), nan=self.fault == "nan")
                q.reply(q.key_expr, encode_solve_reply(SolveReply("fake", "fake", results)))
            finally:
                q.drop()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for q in self._held:
            q.drop()
        if self._token is not None:
            self._token.undeclare()
        self._qbl.undeclare()
        self.session.close()


class StopWorkerAt:
    """An `on_step` hook that stops a worker process with SIGSTOP at step `at` and never resumes
    it; `close()` kills it (a stopped process cannot take SIGTERM)."""

    def __init__(self, pid: int, at: int):
        self.pid, self.at, self.stopped = pid, at, False

    def __call__(self, out) -> None:
        if not self.stopped and out.step >= self.at:
            os.kill(self.pid, signal.SIGSTOP)
            self.stopped = True

    def close(self) -> None:
        if self.stopped:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
