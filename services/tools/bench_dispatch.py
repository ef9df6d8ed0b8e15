"""`lucidgames bench dispatch`: throughput and per-game overhead of the worker pool."""

from __future__ import annotations

import numpy as np
import zenoh

from lucidgames.protocol.messages import GameJob
from lucidgames.protocol.session import make_config

from lucidgames.services.dispatch.dispatcher import Dispatcher

from lucidgames.services.dispatch.report import DispatchOptions
from lucidgames.services.dispatch.pool import WorkerPool
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.protocol.game import GameProblem


def _jobs(games: int, players: int, scenario: str) -> list[GameJob]:
    out = []
    for seed in range(games):
        sc = make_scenario(scenario, players, seed)
        out.append(GameJob(f"g{seed}", GameProblem(sc.spec, sc.x0, sc.theta)))
    return out


def _throughput(session, ns: str, workers: int, jobs, connect) -> tuple[float, float]:
    """(games per second, wall time per game not spent solving on some worker [s])."""
    pool = WorkerPool(workers, ns, connect=connect)
    try:
        with Dispatcher(session, ns) as d:
            if not d.wait_for_workers(workers, 60.0):
                raise RuntimeError("workers did not come up")
            d.solve(jobs[: min(4, len(jobs))], batch="warmup")  # imports, layouts, QP workspaces
            rep = d.solve(jobs)
            if rep.failed:
                raise RuntimeError(f"{rep.failed} games failed")
            return len(jobs) / rep.wall_time_s, (rep.wall_time_s - rep.worker_solve_time_s / workers) / len(jobs)
    finally:
        pool.stop()


def bench_dispatch(workers: int, games: int, players: int, scenario: str = "merging",
                   endpoint: str = "tcp/127.0.0.1:7448", namespace: str = "lucidbench") -> dict:
    jobs = _jobs(games, players, scenario)
    with zenoh.open(make_config(listen=[endpoint], host=True)) as s:
        # overhead: one game at a time on one worker, round trip minus the worker's solve
        pool = WorkerPool(1, namespace + "o", connect=[endpoint])
        try:
            with Dispatcher(s, namespace + "o", DispatchOptions(max_in_flight=1)) as d:
                d.wait_for_workers(1, 60.0)
                d.solve(jobs[:2], batch="warmup")
                over = []
                for j in jobs:
                    rep = d.solve([j])
                    over.append(rep.round_trip_s[j.id] - rep.results[j.id].solve_time_s)
        finally:
            pool.stop()
        rate_k, idle_k = _throughput(s, namespace + "k", workers, jobs, [endpoint])
        rate_1, idle_1 = _throughput(s, namespace + "1", 1, jobs, [endpoint]) if workers > 1 else (rate_k, idle_k)
    return {"benchmark": "dispatch", "workers": workers, "games": games, "players": players,
            "games_per_s": rate_k, "overhead_median_ms": 1e3 * float(np.median(over)),
            "speedup_vs_1_worker": rate_k / rate_1,
            # with games in flight (the default dispatch) a worker has the next one at hand
            # when it replies: what one pipelined worker spends per game on anything but solving
            "pipelined_overhead_ms": 1e3 * idle_1}
