"""`lucidgames calibrate`: choose the estimator's settings on calibration seeds, then score the
choice and the baseline on held-out seeds that took no part in it. The study's seeds (0-49)
are neither."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from lucidgames.services.estimation.settings import Settings, describe
from lucidgames.services.sim.episode import Episode, EpisodeConfig, Infrastructure, run_episode
from lucidgames.services.sim.simulator import PAPER_WORLD
from lucidgames.services.tools.evaluation import _quartiles, _series
from lucidgames.services.tools.report import PAPER_FALLS, _fall, oracle_timing

# a setting whose beliefs leave more drivers' parameters than this beyond 3 standard deviations
# at the end is overconfident, whatever its error (a Gaussian leaves 0.3 %)
OVERCONFIDENT_SHARE = 0.1
TIMES_S = (1.0, 2.0, 3.0)


@dataclass(frozen=True)
class CalibrationConfig:
    candidates: tuple[Settings, ...]  # the first is the baseline
    seeds: tuple[int, ...] = tuple(range(1000, 1008))
    held_out: tuple[int, ...] = tuple(range(2000, 2008))
    scenarios: tuple[str, ...] = ("overtaking", "merging", "obstacle")
    players: int = 3
    duration_s: float = 6.0
    world: str = PAPER_WORLD
    observe: str = "full"  # what the world observes of the others (services.sim.simulator.WorldOptions)
    position_noise_m: float | None = None
    workers: int = 2
    namespace: str = "lucidcal"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7451",)
    connect: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.candidates:
            raise ValueError("calibrate: give at least one candidate")
        if set(self.seeds) & set(self.held_out):
            raise ValueError(f"calibrate: seeds {sorted(set(self.seeds) & set(self.held_out))} are both "
                             "calibration and held-out")
        if set(self.seeds + self.held_out) & set(range(50)):
            raise ValueError("calibrate: seeds 0-49 are the study's; choose others")


def beyond_3_std(ep: Episode) -> tuple[int, int]:
    """(parameters whose final belief is more than 3 standard deviations off the truth, all)."""
    last = ep.rows[-1]
    if last["belief_mean"] is None:
        return 0, 0
    mean, cov = np.array(last["belief_mean"]), np.array(last["belief_cov"])
    truth = np.array(ep.rows[0]["theta_true"])
    z = np.abs(mean - truth) / np.sqrt(np.maximum(np.diag(cov), 1e-12))
    return int(np.sum(z > 3.0)), int(z.size)


def _score(series: dict, dt: float, n: int) -> dict:
    """Per scenario: the ratio to the oracle at 1, 2, 3 s, the absolute gap at 1 s [m], the time
    from which the median error stays within 1.5x of the oracle's, the parameter errors' fall,
    and the share beyond 3 standard deviations."""
    out = {}
    for scen, s in series.items():
        t = [k * dt for k in range(n)]
        ms = {m: {"prediction_error_m": _quartiles([x["prediction_error_m"] for x in s[m]], n)} for m in ("lucidgames", "oracle")}
        timing = oracle_timing({"scenarios": {scen: {"t": t, "methods": ms}}}, factor=1.5)[scen]
        a = np.array([np.nan if v is None else v for v in ms["lucidgames"]["prediction_error_m"]["median"]])
        b = np.array([np.nan if v is None else v for v in ms["oracle"]["prediction_error_m"]["median"]])
        j = int(round(1.0 / dt))
        falls = {k: _fall(_quartiles([x[f"{k}_rel_error"] for x in s["lucidgames"]], n)) for k in ("speed", "lane", "aggressiveness")}
        off, total = np.sum([x["beyond"] for x in s["lucidgames"]], axis=0)
        out[scen] = {"ratio_at": timing["ratio_at"], "gap_at_1_m": float(a[j] - b[j]) if np.isfinite(a[j] - b[j]) else None,
                     "within_1_5x_from_s": timing["time_to_oracle_s"], "fall": falls,
                     "beyond_3_std": float(off / total) if total else None}
    return out


def objective(scores: dict) -> float:
    """The mean over scenarios and 1, 2, 3 s of the log ratio to the oracle: lower is better."""
    logs = [np.log(r) for s in scores.values() for r in s["ratio_at"].values() if r is not None and r > 0]
    return float(np.mean(logs)) if logs else float("inf")


def claims_met(scores: dict) -> int:
    """How many of the paper's parameter claims (`PAPER_FALLS`, per scenario) are met."""
    falls = [s.get("fall") or {} for s in scores.values()]
    return sum(1 for f in falls for k, target in PAPER_FALLS.items() if (f.get(k) or 0.0) >= target)


def choose(scored: list[dict]) -> int:
    """The index of the chosen setting among those that are not overconfident (the baseline,
    0, if all are): the most of the paper's parameter claims met, then the lowest objective.
    The claims are the paper's results, so a setting is not chosen for its prediction alone
    over one that meets more of them."""
    eligible = [i for i, c in enumerate(scored)
                if all((s["beyond_3_std"] or 0.0) <= OVERCONFIDENT_SHARE for s in c["scenarios"].values())]
    return min(eligible or [0], key=lambda i: (-claims_met(scored[i]["scenarios"]), scored[i]["objective"]))


def episode_config(cfg: CalibrationConfig, scenario: str, seed: int, settings: Settings | None) -> EpisodeConfig:
    """The episode of lucidgames at `settings` (the oracle if None) on one calibration seed."""
    method = "oracle" if settings is None else "lucidgames"
    return EpisodeConfig(scenario=scenario, players=cfg.players, method=method, seed=seed, duration_s=cfg.duration_s,
                         namespace=cfg.namespace, scene=f"cal-{scenario}-{seed}-{method}", world=cfg.world,
                         estimator=settings or (), observe=cfg.observe, position_noise_m=cfg.position_noise_m)


def _episodes(infra, cfg: CalibrationConfig, seeds, settings: Settings | None, progress) -> tuple[dict, float]:
    """scenario -> list of per-run series of lucidgames at `settings` (the oracle if None)."""
    out, dt = {}, 0.15
    for scen in cfg.scenarios:
        runs = []
        for seed in seeds:
            ep = run_episode(episode_config(cfg, scen, seed, settings), infra=infra)
            dt = ep.spec.dt
            x = _series(ep)
            if settings is not None:
                x["beyond"] = beyond_3_std(ep)
            runs.append(x)
            if progress:
                progress(scen, seed, "oracle" if settings is None else describe(settings))
        out[scen] = runs
    return out, dt


def run_calibration(cfg: CalibrationConfig, progress=None) -> dict:
    """Every candidate on the calibration seeds; the best by `objective` among those not
    overconfident is chosen, and it and the baseline are scored on the held-out seeds."""
    n = int(round(cfg.duration_s / 0.15))
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect) as infra:
        def scored(seeds, settings, oracle):
            got, dt = _episodes(infra, cfg, seeds, settings, progress)
            sc = _score({s: {"lucidgames": got[s], "oracle": oracle[s]} for s in cfg.scenarios}, dt, n)
            return {"settings": describe(settings), "scenarios": sc, "objective": objective(sc)}

        oracle, _ = _episodes(infra, cfg, cfg.seeds, None, progress)
        calibration = [scored(cfg.seeds, c, oracle) for c in cfg.candidates]
        chosen = choose(calibration)
        held = []
        if cfg.held_out:
            oracle_h, _ = _episodes(infra, cfg, cfg.held_out, None, progress)
            held = [scored(cfg.held_out, cfg.candidates[i], oracle_h) for i in sorted({0, chosen})]
    return {"config": {"seeds": list(cfg.seeds), "held_out": list(cfg.held_out), "scenarios": list(cfg.scenarios),
                       "players": cfg.players, "duration_s": cfg.duration_s, "world": cfg.world,
                       "observe": cfg.observe, "position_noise_m": cfg.position_noise_m},
            "calibration": calibration, "chosen": describe(cfg.candidates[chosen]), "held_out": held}


def _fmt(v, unit="x") -> str:
    return "-" if v is None else f"{v:.2f}{unit}"


def _table(rows: list[dict], scenarios) -> list[str]:
    lines = ["| settings | scenario | vs oracle 1 / 2 / 3 s | gap at 1 s | within 1.5x from | speed / lane / aggr. fall "
             "| beyond 3 std | objective |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        for s in scenarios:
            x = r["scenarios"][s]
            at = " / ".join(_fmt(v) for v in x["ratio_at"].values())
            fall = " / ".join(_fmt(x["fall"][k]) for k in ("speed", "lane", "aggressiveness"))
            share = "-" if x["beyond_3_std"] is None else f"{100 * x['beyond_3_std']:.0f} %"
            lines.append(f"| `{r['settings']}` | {s} | {at} | {_fmt(x['gap_at_1_m'], ' m')} | "
                         f"{_fmt(x['within_1_5x_from_s'], ' s')} | {fall} | {share} | {r['objective']:.3f} |")
    return lines


def _observed(c: dict) -> str:
    if c.get("observe", "full") == "full":
        return ""
    noise = c.get("position_noise_m")
    return ", the others seen by position alone" + ("" if noise is None else f" at {noise:g} m of noise")


def write_calibration(result: dict, out_dir: str) -> str:
    """calibration.json and calibration.md in out_dir; returns the markdown's path."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "calibration.json"), "w") as f:
        json.dump(result, f, indent=1)
    c, scen = result["config"], result["config"]["scenarios"]
    lines = ["# Estimator calibration", "",
             f"Made by `lucidgames calibrate` ({c['world']} world, {c['players']} players, {c['duration_s']:g} s "
             f"episodes{_observed(c)}). Chosen on seeds {c['seeds'][0]}-{c['seeds'][-1]}, reported on the held-out seeds "
             f"{c['held_out'][0]}-{c['held_out'][-1]} (the study's seeds 0-49 are neither). "
             "Ratios are of median 3 s prediction errors, lucidgames over the oracle; the objective is their mean "
             f"log over scenarios and 1, 2, 3 s; a setting leaving more than {100 * OVERCONFIDENT_SHARE:.0f} % of "
             "the drivers' parameters beyond 3 standard deviations at the end is not chosen. Of the rest, the one "
             "meeting the most of the paper's claims on the parameters' falls ("
             + ", ".join(f"{k} {v:g}x" for k, v in PAPER_FALLS.items())
             + ", per scenario) is chosen, and among those the lowest objective.", "",
             f"Chosen: `{result['chosen']}`.", "", "## Calibration seeds", ""]
    lines += _table(result["calibration"], scen)
    if result["held_out"]:
        lines += ["", "## Held-out seeds: the baseline and the choice", ""] + _table(result["held_out"], scen)
    path = os.path.join(out_dir, "calibration.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path
