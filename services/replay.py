"""`lucidgames replay`: recorded traffic through the real coordinator over Zenoh, lock-step, and
every other vehicle's 3 s prediction scored against the logged future beside constant velocity.

The log's robot drives as logged (the coordinator's controls are not applied), so the results
do not depend on the machine's speed. A log is resampled at the scene's knot period.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from lucidgames.protocol.messages import Observation

from .coordinator import CoordinatorCore
from .episode import Infrastructure, run_lockstep
from .planner import constant_velocity_predictions
from .replay_log import Selection, log_files, read_log, select
from .scene import SceneConfig, load_scene


class LogWorld:
    """A recorded selection with the simulator's world interface; `advance` ignores the control."""

    def __init__(self, sel: Selection, spec):
        self.sel, self.spec = sel, spec
        self.step_index = 0

    @property
    def x(self) -> np.ndarray:
        return self.sel.X[self.step_index]

    @property
    def t(self) -> float:
        return float(self.sel.t[self.step_index])

    def observe(self) -> Observation:
        return Observation("", self.step_index, self.t, self.x.copy())

    def clearance(self) -> float:
        r = np.asarray(self.spec.radii)
        d = np.linalg.norm(self.x[1:, :2] - self.x[0, :2], axis=-1) - r[1:] - r[0]
        return float(np.min(d, initial=np.inf))

    def agent_clearance(self) -> float:
        return np.inf

    def advance(self, u_robot) -> None:
        self.step_index += 1


@dataclass(frozen=True)
class ReplayConfig:
    logs: tuple[str, ...]  # CSV files or folders of them
    scene_file: str
    robot: str | None = None
    method: str = "lucidgames"
    workers: int = 2
    namespace: str = "lucidreplay"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7451",)
    connect: tuple[str, ...] = ()
    config_file: str | None = None


@dataclass
class SceneScore:
    """One replayed selection: per step and vehicle, the ADE [m] of the method and of constant
    velocity (NaN where the logged future does not cover the horizon)."""

    selection: Selection
    ade: np.ndarray  # (T, A)
    ade_cv: np.ndarray  # (T, A)
    step_ms: list[float]
    games: int
    failed: int
    speed_error_final: np.ndarray  # (A,) relative, NaN without ground truth


def score(sel: Selection, predictions: list[np.ndarray], n_knots: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(ADE of the predictions, ADE of constant velocity), each (T, A): the mean over knots
    1..N-1 of the position error against the log, for every step whose future is logged."""
    T, M = sel.X.shape[:2]
    ade, cv = np.full((T, M - 1), np.nan), np.full((T, M - 1), np.nan)
    for k, pred in enumerate(predictions):
        if k + n_knots - 1 >= T:
            break
        future = sel.X[k + 1: k + n_knots, 1:, :2].transpose(1, 0, 2)  # (A, N-1, 2)
        ade[k] = np.mean(np.linalg.norm(pred[1:, 1:, :2] - future, axis=-1), axis=1)
        straight = constant_velocity_predictions(sel.X[k, 1:], n_knots, dt)
        cv[k] = np.mean(np.linalg.norm(straight[:, 1:, :2] - future, axis=-1), axis=1)
    return ade, cv


def replay_selection(infra: Infrastructure, scene: SceneConfig, sel: Selection, method: str, name: str) -> SceneScore:
    spec = scene.spec(len(sel.ids))
    outputs, reports = [], []

    def solve_batch(jobs):
        rep = infra.dispatcher.solve(jobs)
        reports.append(rep)
        return rep

    core = CoordinatorCore(spec, np.zeros(3), method, solve_batch, estimator=scene.estimator, initial=scene.initial)
    run_lockstep(infra.session, infra.namespace, name, core, LogWorld(sel, spec), len(sel.t) - 1, outputs.append)
    ade, cv = score(sel, [o.prediction for o in outputs], spec.n_knots, spec.dt)
    speed_err = np.full(len(sel.ids) - 1, np.nan)
    if outputs and outputs[-1].belief is not None:
        est = outputs[-1].belief.mean.reshape(-1, 3)[:, 0]
        truth = sel.desired_speed[1:]
        speed_err = np.abs(est - truth) / np.abs(truth)
    return SceneScore(sel, ade, cv, [1e3 * o.step_time_s for o in outputs], sum(o.games for o in outputs),
                      sum(o.failed for o in outputs), speed_err)


def run_replay(cfg: ReplayConfig, progress=None) -> tuple[dict, list[SceneScore]]:
    scene = load_scene(cfg.scene_file)
    files = [f for p in cfg.logs for f in log_files(p)]
    scores = []
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect, cfg.config_file) as infra:
        if cfg.method in ("lucidgames", "robust"):
            infra.require_workers()
        for i, f in enumerate(files):
            log = read_log(f)
            robot = cfg.robot or scene.robot.id or log.first_id
            sel = select(log, robot, scene.players, scene.dt)
            if len(sel.t) < 2:
                continue
            scores.append(replay_selection(infra, scene, sel, cfg.method, f"replay-{i}"))
            if progress:
                progress(os.path.basename(f))
    return summarise(cfg, files, scores, scene), scores


def _stats(a: np.ndarray) -> dict:
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)) if a.size else None, "mean": float(np.mean(a)) if a.size else None}


def summarise(cfg: ReplayConfig, files: list[str], scores: list[SceneScore], scene: SceneConfig) -> dict:
    ade = np.concatenate([s.ade.ravel() for s in scores]) if scores else np.zeros(0)
    cv = np.concatenate([s.ade_cv.ravel() for s in scores]) if scores else np.zeros(0)
    steps = np.array([v for s in scores for v in s.step_ms])
    T = max((len(s.selection.t) for s in scores), default=0)
    by_t = {"t": [round(k * scene.dt, 6) for k in range(T)], cfg.method: [], "constant-velocity": []}
    for k in range(T):
        rows = [s for s in scores if k < len(s.selection.t)]
        for key, arr in ((cfg.method, "ade"), ("constant-velocity", "ade_cv")):
            vals = np.concatenate([getattr(s, arr)[k] for s in rows]) if rows else np.zeros(0)
            vals = vals[np.isfinite(vals)]
            by_t[key].append(float(np.median(vals)) if vals.size else None)
    speed = np.concatenate([s.speed_error_final for s in scores]) if scores else np.zeros(0)
    return {
        "replay": {"logs": len(files), "vehicles": int(sum(len(s.selection.ids) for s in scores)),
                   "steps": int(steps.size), "scene": scene.name, "method": cfg.method},
        "ade_m": {cfg.method: _stats(ade), "constant-velocity": _stats(cv)},
        "ade_by_time": by_t,
        "desired_speed_rel_error_final": {"median": _stats(speed)["median"]},
        "step_ms": {"p50": float(np.percentile(steps, 50)) if steps.size else None,
                    "p99": float(np.percentile(steps, 99)) if steps.size else None,
                    "max": float(np.max(steps)) if steps.size else None},
        "games": {"solved": int(sum(s.games - s.failed for s in scores)), "failed": int(sum(s.failed for s in scores))},
    }


def write_replay_report(summary: dict, scores: list[SceneScore], out: str) -> None:
    """report.md and figures (ADE over time for both methods; trajectories with predictions)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    m = summary["replay"]["method"]
    by = summary["ade_by_time"]
    fig, ax = plt.subplots(figsize=(8, 4))
    for key, colour in ((m, "tab:orange"), ("constant-velocity", "tab:gray")):
        v = np.array([np.nan if x is None else x for x in by[key]], float)
        ax.plot(by["t"], v, label=key, color=colour)
    ax.set_xlabel("t [s]"); ax.set_ylabel("median ADE over 3 s [m]"); ax.legend(); ax.grid(alpha=0.3)
    fig.tight_layout(); fig.savefig(os.path.join(out, "ade_over_time.png"), dpi=110); plt.close(fig)
    a = summary["ade_m"]
    lines = ["# Replay", "", f"{summary['replay']['logs']} log(s), {summary['replay']['vehicles']} vehicles in games, "
             f"{summary['replay']['steps']} steps, scene `{summary['replay']['scene']}`.", "",
             "| method | median ADE [m] | mean ADE [m] |", "| --- | --- | --- |"]
    for key in (m, "constant-velocity"):
        lines.append(f"| {key} | {a[key]['median']} | {a[key]['mean']} |")
    s = summary["step_ms"]
    lines += ["", f"Step time p50 {s['p50']} ms, p99 {s['p99']} ms, max {s['max']} ms; games solved "
              f"{summary['games']['solved']}, failed {summary['games']['failed']}; final desired-speed error "
              f"(median, relative) {summary['desired_speed_rel_error_final']['median']}.", "",
              "![ADE over time](ade_over_time.png)", ""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))
