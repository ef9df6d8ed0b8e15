"""Real Zenoh sessions and worker processes on loopback for tests: a free port per test,
multicast scouting off, every session closed, every process ended."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import time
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


def stop_processes(procs) -> None:
    """Terminate each process, then kill any that has not ended in 20 s."""
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()


def wait_for_line(log, text: str, timeout_s: float = 60.0) -> bool:
    """Whether `text` appears in the file `log` (a pathlib.Path) within timeout_s."""
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    return text in log.read_text()

