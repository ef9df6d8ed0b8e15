"""`lucidgames bench step`: per-step time of estimator + planner in the closed loop (the
paper's timing table), on the ramp-merging scenario."""

from __future__ import annotations

import numpy as np

from .episode import EpisodeConfig, run_episode


def bench_step(players: list[int], workers: int, duration_s: float = 12.0, seeds: int = 4,
               method: str = "lucidgames", scenario: str = "merging", progress_factory=None) -> dict:
    results = []
    for M in players:
        times = []
        for seed in range(seeds):
            cfg = EpisodeConfig(scenario=scenario, players=M, method=method, seed=seed, duration_s=duration_s,
                                workers=workers, namespace=f"lucidbench{M}", listen=("tcp/127.0.0.1:7449",))
            ep = run_episode(cfg, progress_factory)
            times += [o.step_time_s for o in ep.outputs[1:]]  # step 0 has no estimator update
        t = np.array(times)
        results.append({"players": M, "workers": workers, "scenario": scenario, "method": method,
                        "steps": int(t.size), "step_mean_ms": 1e3 * float(t.mean()),
                        "step_std_ms": 1e3 * float(t.std()), "step_median_ms": 1e3 * float(np.median(t)),
                        # the tail is what a robot feels
                        "step_p50_ms": 1e3 * float(np.percentile(t, 50)), "step_p95_ms": 1e3 * float(np.percentile(t, 95)),
                        "step_p99_ms": 1e3 * float(np.percentile(t, 99)), "step_max_ms": 1e3 * float(t.max()),
                        "hz": float(1.0 / t.mean())})
    return {"benchmark": "step", "results": results}
