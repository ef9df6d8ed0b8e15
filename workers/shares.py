"""A worker's time shared between its requesters: the coordinators that send it games, each
named by the scene in its solve key (`keys.worker_solve`; a secured router lets a scene's
coordinator certificate use only its own). Each requester has a queue of its own, bounded, and
games of its own in progress; the worker's rounds go to the requester that has had the least of
its time (start-time fair queueing), so heavy requests from one requester cost another at most
the round in progress, however many it sends.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

from lucidgames.protocol import keys
from lucidgames.protocol.messages import BUSY_PREFIX, REFUSAL_PREFIX, oversized_request

from .lockstep import Lockstep

MAX_REQUESTERS = 32  # with queries queued at once; one more requester is answered busy
# [s] of the worker's time a requester that comes back from idle may have ahead of the others:
# enough for a small game's answer before the next round of a heavy one
CREDIT_S = 0.05


def refuse(query, why: str) -> None:
    try:
        query.reply_err(why.encode())
    finally:
        query.drop()


class Inbox:
    """The queries waiting to be taken in, by requester: at most `limit` each, of at most
    `requesters` requesters; the others are answered busy on the network thread that brought
    them (a reply and a drop: no solve, no decode)."""

    def __init__(self, namespace: str, worker: str, limit: int, requesters: int = MAX_REQUESTERS):
        self.ns, self.worker, self.limit, self.requesters = namespace, worker, limit, requesters
        self._queues: dict[str, deque] = {}
        self._ready = threading.Condition()

    def put(self, query) -> None:
        too_big = oversized_request(len(query.payload) if query.payload is not None else 0)
        if too_big:  # refused before a copy of it is made, or it waits in the queue
            refuse(query, REFUSAL_PREFIX + too_big)
            return
        who = keys.solve_requester(self.ns, self.worker, str(query.key_expr))
        if who is None:
            refuse(query, f"{REFUSAL_PREFIX}solve key {query.key_expr} names no requester")
            return
        with self._ready:
            q = self._queues.get(who)
            if q is None and len(self._queues) >= self.requesters:
                why = f"{BUSY_PREFIX}{self.requesters} requesters queued"
            elif q is not None and len(q) >= self.limit:
                why = f"{BUSY_PREFIX}{self.limit} requests queued"
            else:
                self._queues.setdefault(who, deque()).append(query)
                self._ready.notify()
                return
        refuse(query, why)

    def wait(self, timeout: float) -> None:
        """Until a query is queued or `timeout` [s] has passed."""
        with self._ready:
            if not self._queues:
                self._ready.wait(timeout)

    def requesters_waiting(self) -> list[str]:
        with self._ready:
            return list(self._queues)

    def take(self, who: str):
        """`who`'s oldest query, or None."""
        with self._ready:
            q = self._queues.get(who)
            if not q:
                return None
            query = q.popleft()
            if not q:
                del self._queues[who]
            return query


class Share:
    """One requester's games in progress (urgent ones iterate first) and the worker time [s]
    its rounds have had, counted from the worker's virtual clock."""

    def __init__(self, make: Callable[[], Lockstep], tag: float):
        self.pool, self.urgent, self.tag = make(), make(), tag

    def __len__(self) -> int:
        return len(self.pool) + len(self.urgent)

    def round(self) -> None:
        t = time.perf_counter()
        (self.urgent if self.urgent else self.pool).round()
        self.tag += time.perf_counter() - t


class Shares:
    """The requesters with games in progress, and whose round is next."""

    def __init__(self, make: Callable[[], Lockstep]):
        self._make, self._by = make, {}
        self.clock = 0.0  # the start tag of the round last given

    def of(self, who: str) -> Share:
        s = self._by.get(who)
        if s is None:
            s = self._by[who] = Share(self._make, self.clock - CREDIT_S)
        return s

    def __bool__(self) -> bool:
        return any(self._by.values())

    def round(self) -> None:
        """One round of the requester with the least worker time; requesters left with no
        games are forgotten (one coming back starts from the clock, less `CREDIT_S`)."""
        busy = [s for s in self._by.values() if s]
        if busy:
            s = min(busy, key=lambda s: s.tag)
            self.clock = max(self.clock, s.tag)
            s.round()
        self._by = {who: s for who, s in self._by.items() if s}
