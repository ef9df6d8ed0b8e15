"""`python -m workers`: one worker process (what `lucidgames worker` spawns)."""

import argparse
import os

from lucidgames.protocol.keys import DEFAULT_NAMESPACE
from lucidgames.protocol.session import add_connection_args

from .worker import run_worker_process


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m workers")
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    p.add_argument("--exit-with-parent", action="store_true", help="end when the starting process is gone")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by this much (os.nice)")
    p.add_argument("--identity", default=None, help="with --secure: the certificate to take (a per-worker one)")
    p.add_argument("--worker-id", default=None, help="this worker's id (default: made from the host and process)")
    add_connection_args(p)
    a = p.parse_args(argv)
    if a.nice < 0:
        p.error("--nice: a worker may only lower its priority (>= 0)")
    if a.nice:
        os.nice(a.nice)
    run_worker_process(a.connect, a.listen, a.config, a.namespace, a.exit_with_parent, a.secure, a.identity,
                       a.worker_id)


if __name__ == "__main__":
    main()
