"""`lucidgames bench step`: per-step time of estimator + planner in the closed loop (the
paper's timing table), on the ramp-merging scenario, and the latency from each observation to
its control; with `--deadline` the share of steps that published their control in time, with
`--fault` the same episodes with a fault of `services.tools.faults` beside clean ones, to compare
what they estimated, and with `--realtime` a world that observes at its own period instead of
waiting for each control."""

from __future__ import annotations

import uuid
from collections import Counter

import numpy as np

from lucidgames.services.sim.episode import EpisodeConfig, Infrastructure, episode_scenario, run_episode
from lucidgames.services.tools.faults import FAULTS, FakeWorker, StopWorkerAt

LISTEN = "tcp/127.0.0.1:7449"


def _episode(cfg: EpisodeConfig, fault: str, progress_factory=None):
    """One episode on infrastructure of its own with `fault`: a worker stopped a third of the way
    in, or a fake worker there from the start."""
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect) as infra:
        infra.require_workers()
        hook, fake = None, None
        if fault == "hang-worker":
            dt = episode_scenario(cfg.scenario, cfg.players, cfg.seed)[0].spec.dt
            hook = StopWorkerAt(infra.pool.pids[0], int(round(cfg.duration_s / dt)) // 3)
        elif fault != "none":
            target = infra.dispatcher.live_workers()[0]
            fake = FakeWorker(fault, list(cfg.listen), cfg.namespace, target)
            if fault != "rogue" and not infra.dispatcher.wait_for_workers(cfg.workers + 1, 30.0):
                raise RuntimeError("bench: the fake worker did not join")
        try:
            return run_episode(cfg, progress_factory, infra, on_step=hook)
        finally:
            if hook is not None:
                hook.close()
            if fake is not None:
                fake.close()


def _stats(eps, deadline_s: float | None, realtime: bool = False) -> dict:
    t = np.array([o.step_time_s for ep in eps for o in ep.outputs[1:]])  # step 0 has no estimator update
    # from the observation's arrival to the control: the step's own time, less the update
    # after the control and plus any wait behind the step before
    c = np.array([o.control_latency_s for ep in eps for o in ep.outputs[1:]])
    pred = [r["prediction_error_m"] for ep in eps for r in ep.rows if r["prediction_error_m"] is not None]
    final = {k: float(np.mean([ep.summary["final_rel_error"][k] for ep in eps]))
             for k in ("speed", "lane", "aggressiveness")}
    out = {"steps": int(t.size), "step_mean_ms": 1e3 * float(t.mean()), "step_std_ms": 1e3 * float(t.std()),
           "step_median_ms": 1e3 * float(np.median(t)),
           # the tail is what a robot feels
           "step_p50_ms": 1e3 * float(np.percentile(t, 50)), "step_p95_ms": 1e3 * float(np.percentile(t, 95)),
           "step_p99_ms": 1e3 * float(np.percentile(t, 99)), "step_max_ms": 1e3 * float(t.max()),
           "control_p50_ms": 1e3 * float(np.percentile(c, 50)), "control_p95_ms": 1e3 * float(np.percentile(c, 95)),
           "control_p99_ms": 1e3 * float(np.percentile(c, 99)), "control_max_ms": 1e3 * float(c.max()),
           # on a sensor's clock the steps come at its rate, whatever they take
           "hz": None if realtime else float(1.0 / t.mean()),
           # None for episodes shorter than the horizon: no prediction has its future observed
           "prediction_error_m": float(np.mean(pred)) if pred else None, "final_rel_error": final,
           "missed_controls": int(sum(ep.summary["missed_controls"] for ep in eps)),
           "late_games": int(sum(ep.summary["late_games"] for ep in eps)),
           "rejected_answers": int(sum(ep.summary["rejected_answers"] for ep in eps)),
           "failed_games": int(sum(ep.summary["failed"] for ep in eps))}
    if deadline_s is not None:
        out["deadline_met"] = float(np.mean(c <= deadline_s))
    steps = [o for ep in eps for o in ep.outputs[1:]]
    out["fallback_share"] = float(np.mean([bool(o.fallback) for o in steps]))
    if realtime:  # a control before the next observation
        out["period_met"] = float(np.mean(c <= eps[0].spec.dt))
    # the estimator's steps by what their update was: done, "done late" (a batch that outran its
    # step landed), deferred (its batch outran this step), skipped (why: "skipped: ...")
    kinds = Counter(o.update.split(":")[0] for o in steps)
    out["updates"] = dict(sorted(kinds.items()))
    return out


def bench_step(players: list[int], workers: int, duration_s: float = 12.0, seeds: int = 4,
               method: str = "lucidgames", scenario: str = "merging", progress_factory=None,
               deadline_s: float | None = None, fault: str = "none", realtime: bool = False,
               pipeline: bool | None = None, follow_sensor: bool = True, observe: str = "full",
               position_noise_m: float | None = None) -> dict:
    if fault not in FAULTS:
        raise ValueError(f"bench step: --fault one of {FAULTS}")
    if fault == "hang-worker" and workers < 2:
        raise ValueError("bench step: --fault hang-worker needs --workers 2 or more")
    runs = ["none"] if fault == "none" else ["none", fault]
    results = []
    for M in players:
        for run in runs:
            eps = []
            for seed in range(seeds):
                cfg = EpisodeConfig(scenario=scenario, players=M, method=method, seed=seed, duration_s=duration_s,
                                    workers=workers, namespace=f"lucidbench{uuid.uuid4().hex[:8]}",
                                    listen=(LISTEN,), deadline_s=deadline_s, realtime=realtime, pipeline=pipeline,
                                    follow_sensor=follow_sensor, observe=observe, position_noise_m=position_noise_m)
                eps.append(_episode(cfg, run, progress_factory))
            entry = {"players": M, "workers": workers, "scenario": scenario, "method": method, "fault": run,
                     "observe": observe, "position_noise_m": position_noise_m,
                     "deadline_s": deadline_s, "realtime": realtime, "pipeline": cfg.solves_ahead,
                     **_stats(eps, deadline_s, realtime)}
            clean = results[-1] if run != "none" else None
            if clean is not None and entry["prediction_error_m"] and clean["prediction_error_m"]:
                entry["prediction_error_vs_clean"] = entry["prediction_error_m"] / clean["prediction_error_m"]
            results.append(entry)
    return {"benchmark": "step", "results": results}
