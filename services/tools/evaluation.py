"""`lucidgames evaluate`: the paper's Monte Carlo study. Every method runs on the same
sampled scenarios (initial states and true parameters from the run's seed); results are
aggregated over runs as medians and quartiles over time."""

from __future__ import annotations

import json
import os
import traceback
from dataclasses import dataclass

import numpy as np

from lucidgames.services.coordinator.core import METHODS
from lucidgames.services.sim.episode import Episode, EpisodeConfig, Infrastructure, relative_errors, run_episode
from lucidgames.services.scene.scenarios import SCENARIOS
from lucidgames.services.sim.simulator import PAPER_WORLD, WORLDS

ESTIMATING = ("lucidgames", "robust")
KINDS = ("speed", "lane", "aggressiveness")


@dataclass(frozen=True)
class StudyConfig:
    scenarios: tuple[str, ...] = SCENARIOS
    players: int = 3
    runs: int = 50
    duration_s: float = 12.0
    seed: int = 0
    workers: int = 2
    methods: tuple[str, ...] = METHODS
    namespace: str = "lucideval"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7450",)
    connect: tuple[str, ...] = ()
    world: str = PAPER_WORLD
    estimator: tuple[tuple[str, object], ...] = ()  # settings by name (services.estimation.settings)
    observe: str = "full"  # what the world observes of the others (services.sim.simulator.WorldOptions)
    position_noise_m: float | None = None


def _series(ep: Episode) -> dict:
    """Per-step series of one episode (lists of floats, NaN where unknown)."""
    rows = ep.rows
    out = {"prediction_error_m": [np.nan if r["prediction_error_m"] is None else r["prediction_error_m"] for r in rows],
           "robot_speed_mps": [r["robot_speed_mps"] for r in rows],
           "step_time_s": [r["step_time_s"] for r in rows]}
    if ep.config.method in ESTIMATING:
        tt = np.array(rows[0]["theta_true"])
        errs = [relative_errors(np.array(r["belief_mean"]), tt, ep.spec.road.lane_width) for r in rows]
        for k in KINDS:
            out[f"{k}_rel_error"] = [e[k] for e in errs]
    return out


def _quartiles(runs: list[list[float]], n: int) -> dict:
    a = np.full((len(runs), n), np.nan)
    for i, r in enumerate(runs):
        a[i, : min(n, len(r))] = r[:n]
    def clean(v):
        return [None if not np.isfinite(x) else float(x) for x in v]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return {"median": clean(np.nanmedian(a, 0)), "q1": clean(np.nanpercentile(a, 25, 0)),
                    "q3": clean(np.nanpercentile(a, 75, 0))}


def run_study(cfg: StudyConfig, out_dir: str, progress=None) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    raw: dict = {s: {m: [] for m in cfg.methods} for s in cfg.scenarios}
    fails: dict = {s: {m: [] for m in cfg.methods} for s in cfg.scenarios}
    dt = None
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect) as infra:
        for scen in cfg.scenarios:
            for r in range(cfg.runs):
                for m in cfg.methods:
                    ec = EpisodeConfig(scenario=scen, players=cfg.players, method=m, seed=cfg.seed + r,
                                       duration_s=cfg.duration_s, namespace=cfg.namespace, scene=f"eval-{scen}-{r}-{m}",
                                       world=cfg.world, estimator=cfg.estimator, observe=cfg.observe,
                                       position_noise_m=cfg.position_noise_m)
                    try:
                        ep = run_episode(ec, infra=infra)
                        dt = ep.spec.dt
                        missed = ep.summary["missed_controls"]
                        if missed:  # the method's controller did not answer: not its result
                            raise RuntimeError(f"the coordinator answered no control in {missed} of "
                                               f"{ep.summary['steps']} steps")
                        raw[scen][m].append({"seed": ec.seed, "summary": ep.summary, "series": _series(ep)})
                    except Exception as exc:  # a failed run is recorded, never dropped
                        fails[scen][m].append({"seed": ec.seed, "error": f"{type(exc).__name__}: {exc}",
                                               "trace": traceback.format_exc(limit=3)})
                    if progress:
                        progress(scen, r, m)
    n = int(round(cfg.duration_s / (dt or 0.15)))
    summary: dict = {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
                     "scenarios": {}}
    for scen in cfg.scenarios:
        t = [k * (dt or 0.15) for k in range(n)]
        methods = {}
        for m in cfg.methods:
            runs = raw[scen][m]
            entry = {"runs": len(runs) + len(fails[scen][m]), "failed_runs": len(fails[scen][m]),
                     "failures": [f["error"] for f in fails[scen][m]]}
            entry["prediction_error_m"] = _quartiles([x["series"]["prediction_error_m"] for x in runs], n)
            entry["robot_speed_mps"] = _quartiles([x["series"]["robot_speed_mps"] for x in runs], n)
            if m in ESTIMATING:
                for k in KINDS:
                    entry[f"{k}_rel_error"] = _quartiles([x["series"][f"{k}_rel_error"] for x in runs], n)
            entry["collisions"] = int(sum(x["summary"]["collisions"] > 0 for x in runs))
            entry["collision_steps"] = int(sum(x["summary"]["collisions"] for x in runs))
            entry["agent_collisions"] = int(sum(x["summary"]["agent_collisions"] > 0 for x in runs))
            entry["progress_m"] = float(np.median([x["summary"]["progress_m"] for x in runs])) if runs else None
            entry["step_mean_ms"] = float(np.mean([x["summary"]["step_mean_ms"] for x in runs])) if runs else None
            entry["games"] = int(sum(x["summary"]["games"] for x in runs))
            entry["failed_games"] = int(sum(x["summary"]["failed"] for x in runs))
            methods[m] = entry
        summary["scenarios"][scen] = {"t": t, "methods": methods}
    world_dir = os.path.join(out_dir, cfg.world)
    os.makedirs(world_dir, exist_ok=True)
    from lucidgames.services.tools.report import write_figures, write_report

    summary["figures"] = write_figures(summary, world_dir)
    with open(os.path.join(world_dir, "summary.json"), "w") as f:
        json.dump(summary, f)
    with open(os.path.join(world_dir, "runs.jsonl"), "w") as f:
        for scen in cfg.scenarios:
            for m in cfg.methods:
                for x in raw[scen][m]:
                    f.write(json.dumps({"scenario": scen, "method": m, "seed": x["seed"], "summary": x["summary"]}) + "\n")
    write_report(studies_in(out_dir), out_dir)
    return summary


def studies_in(out_dir: str) -> dict[str, dict]:
    """world -> summary of every study written in out_dir (one folder per world)."""
    found = {}
    for world in WORLDS:
        path = os.path.join(out_dir, world, "summary.json")
        if os.path.exists(path):
            with open(path) as f:
                found[world] = json.load(f)
    return found
