"""`lucidgames fuzz limits`: requests past the worker's limits, each timed to its refusal, and a
flood of valid ones."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import zenoh

from lucidgames.protocol import codec
from lucidgames.protocol.messages import SolveRequest, encode_solve_request
from lucidgames.services.tools.fuzz import ANSWER_TIMEOUT_S, FuzzBench, _rss_kib, _worker_base


def probe_limits(bench: FuzzBench, flood: int = 500) -> dict:
    """The requests past the limits (1000 players, 10^5 knots, 10^9 iterations, a 100 MB id),
    each timed to its refusal with the worker's memory before and after, then a flood of
    `flood` valid requests at once and the time a valid game sent right after takes."""
    base, jobs = _worker_base()
    pid = bench.worker_pid
    bench.disp.solve(jobs)
    one_game = float(np.median([bench.disp.solve(jobs[:1]).results[jobs[0].id].solve_time_s for _ in range(5)]))
    edits = {"players_1000": lambda g: g["spec"].__setitem__("radii", [1.1] * 1000),
             "knots_1e5": lambda g: g["spec"].__setitem__("n_knots", 100_000),
             "iterations_1e9": lambda g: g.__setitem__("options", {"max_iterations": 10 ** 9}),
             "id_100MB": lambda g: g.__setitem__("id", "x" * (100 << 20))}
    out: dict = {"one_game_s": one_game, "refusals": {}}
    for name, edit in edits.items():
        msg = codec.unpack(codec.pack(base))
        edit(msg["games"][0])
        payload = codec.pack(msg)
        rss0, t0 = _rss_kib(pid), time.perf_counter()
        replies = list(bench.session.get(bench.worker_key, payload=payload, timeout=ANSWER_TIMEOUT_S))
        took = time.perf_counter() - t0
        time.sleep(0.5)  # what the worker frees after its reply
        text = replies[0].err.payload.to_bytes().decode(errors="replace")[:120] if replies and replies[0].err else None
        out["refusals"][name] = {"seconds": took, "refusal": text, "rss_kib_before": rss0, "rss_kib_after": _rss_kib(pid)}
    payload = encode_solve_request(SolveRequest("flood", tuple(jobs[:1])))
    ended: list = []
    for _ in range(flood):
        bench.session.get(bench.worker_key, zenoh.handlers.Callback(lambda r: None, lambda: ended.append(1)),
                          payload=payload, timeout=ANSWER_TIMEOUT_S)
    t0 = time.perf_counter()
    rep = bench.disp.solve([dataclasses.replace(jobs[1], id="after-flood")])
    out["flood"] = {"requests": flood, "valid_game_answered_s": time.perf_counter() - t0,
                    "valid_game_solved": rep.results["after-flood"].solved,
                    "budget_s": jobs[1].options.time_limit_s}
    deadline = time.monotonic() + 60.0
    while len(ended) < flood and time.monotonic() < deadline:
        time.sleep(0.05)
    out["flood"]["flood_gets_ended"] = len(ended)
    return out
