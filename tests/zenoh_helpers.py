"""Real Zenoh sessions and worker processes on loopback for tests: a free port per test,
multicast scouting off, every session closed, every process ended."""

from __future__ import annotations

import contextlib
import socket
import uuid

import zenoh

from lucidgames.protocol.session import make_config
from lucidgames.services.dispatch.pool import WorkerPool


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def unique_namespace() -> str:
    return "t" + uuid.uuid4().hex[:10]


@contextlib.contextmanager
def host_session(endpoint: str):
    with zenoh.open(make_config(listen=[endpoint], host=True)) as s:
        yield s


@contextlib.contextmanager
def workers(count: int, namespace: str, endpoint: str):
    pool = WorkerPool(count, namespace, connect=[endpoint])
    try:
        yield pool
    finally:
        pool.stop()
