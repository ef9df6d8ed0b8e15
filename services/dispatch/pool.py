"""Local worker processes, each a separate interpreter (never a fork of a Zenoh process)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


# how much lower than the process that starts them workers run: where they share cores with a
# coordinator, its control comes first and the estimator's games take what is left
WORKER_NICE = 5


def worker_command(namespace: str, connect: list[str], listen: list[str], config: str | None,
                   secure: str | None = None, nice: int = WORKER_NICE, identity: str | None = None,
                   worker_id: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "lucidgames.workers", "--namespace", namespace, "--exit-with-parent",
           "--nice", str(nice)]
    for ep in connect:
        cmd += ["--connect", ep]
    for ep in listen:
        cmd += ["--listen", ep]
    if config:
        cmd += ["--config", config]
    if secure:
        cmd += ["--secure", secure]
    if identity:
        cmd += ["--identity", identity]
    if worker_id:
        cmd += ["--worker-id", worker_id]
    return cmd


def identity_worker_ids(identity: str | None, count: int) -> list[str | None]:
    """The worker ids of a pool of `count` on one per-worker certificate: the identity itself
    for one, `identity.0` ... for more (the only ids its certificate may serve); None each (ids
    of their own choosing) without one."""
    if identity is None:
        return [None] * count
    return [identity] if count == 1 else [f"{identity}.{i}" for i in range(count)]


def endpoints_for(listen: list[str], index: int) -> list[str]:
    """The listen endpoints of worker `index` of a pool: two processes cannot bind one port, so
    worker i listens on each given port plus i (port 0, any free port, stays 0)."""
    out = []
    for ep in listen:
        head, sep, port = ep.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"--listen {ep!r}: expected PROTOCOL/HOST:PORT")
        p = int(port)
        if p and p + index > 65535:
            raise ValueError(f"--listen {ep!r}: no port {p + index} for worker {index}")
        out.append(f"{head}:{p + index if p else 0}")
    return out


class WorkerPool:
    """K local worker processes; `stop()` ends them (SIGTERM, then SIGKILL)."""

    def __init__(self, count: int, namespace: str, connect: list[str] | None = None,
                 listen: list[str] | None = None, config: str | None = None, quiet: bool = True,
                 secure: str | None = None, nice: int = WORKER_NICE, identity: str | None = None):
        env = dict(os.environ)
        # one solver thread per process: the pool, not BLAS, spreads work over cores
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        out = subprocess.DEVNULL if quiet else None
        self.listen = [endpoints_for(listen or [], i) for i in range(count)]
        ids = identity_worker_ids(identity, count)
        self.procs = [subprocess.Popen(worker_command(namespace, connect or [], self.listen[i], config, secure, nice,
                                                      identity, ids[i]),
                                       env=env, stdout=out, stderr=None) for i in range(count)]

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def alive(self) -> int:
        return sum(p.poll() is None for p in self.procs)

    def stop(self, timeout_s: float = 5.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
