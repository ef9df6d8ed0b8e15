"""`lucidgames replay`: recorded traffic through the real coordinator over Zenoh, lock-step, and
every other vehicle's 3 s prediction scored against the logged future beside constant velocity.

The log's robot drives as logged (the coordinator's controls are not applied), so the results
do not depend on the machine's speed. A log is resampled at the scene's knot period.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

from lucidgames.protocol.messages import Observation

from lucidgames.services.sim.episode import Infrastructure, run_lockstep
from lucidgames.protocol.game import Bounds

from lucidgames.services.planning.planner import constant_velocity_predictions
from lucidgames.services.tools.replay_log import Recording, check_fits, log_files, read_log, record
from lucidgames.services.scene.scene_file import SceneConfig, load_scene
from lucidgames.services.coordinator.tracking import ACCEL_WINDOW_S, TrackedCoordinator, fading_lines


@dataclass(frozen=True)
class Sensing:
    """What the replay's sensor gives of the other vehicles: their full logged state, or their
    positions alone with `position_noise_m` [m] of Gaussian noise; and each of their rows missed
    with probability `drop` (detections lost behind a truck, say). Seeded."""

    observe: str = "full"
    position_noise_m: float = 0.0
    drop: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.observe not in ("full", "positions"):
            raise ValueError(f"replay: observe {self.observe!r}: full or positions")
        if not (np.isfinite(self.position_noise_m) and 0.0 <= self.position_noise_m <= 2.0):
            raise ValueError(f"replay: position noise {self.position_noise_m} m: need 0 to 2 m")
        if not 0.0 <= self.drop < 1.0:
            raise ValueError(f"replay: drop {self.drop}: need a share in [0, 1)")
        if self.observe == "full" and self.position_noise_m > 0:
            raise ValueError("replay: a position noise needs --observe positions")


class LogWorld:
    """A recording with the simulator's world interface; `advance` ignores the control."""

    def __init__(self, rec: Recording, radius: float, sensing: Sensing = Sensing()):
        self.rec, self.radius, self.sensing = rec, radius, sensing
        self.rng = np.random.default_rng(sensing.seed)
        self.step_index = 0

    @property
    def x(self) -> np.ndarray:
        return self.rec.x[self.step_index]

    @property
    def t(self) -> float:
        return float(self.rec.t[self.step_index])

    def observe(self) -> Observation:
        x, ids, s = self.x.copy(), self.rec.ids[self.step_index], self.sensing
        if s.observe == "full" and s.drop == 0.0:
            return Observation("", self.step_index, self.t, x, ids=ids)
        keep = np.ones(len(x), bool)
        keep[1:] = self.rng.random(len(x) - 1) >= s.drop  # the robot's own row is never missed
        std = None
        if s.observe == "positions":
            x[1:, :2] += self.rng.normal(0.0, s.position_noise_m, (len(x) - 1, 2))
            x[1:, 2:] = np.nan
            std = np.full(len(x), max(s.position_noise_m, 0.01))
        return Observation("", self.step_index, self.t, x[keep], ids=tuple(i for i, k in zip(ids, keep) if k),
                           position_std=None if std is None else std[keep])

    def clearance(self) -> float:
        d = np.linalg.norm(self.x[1:, :2] - self.x[0, :2], axis=-1) - 2.0 * self.radius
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
    prediction: str | None = None  # the scene's `estimator.prediction` overridden ("game", "mixture")
    game_prediction: str | None = None  # the scene's `estimator.game_prediction` overridden
    pipeline: bool = False  # each step's estimator games solved ahead (services.coordinator.games); no result changes
    sensing: Sensing | None = None  # what the replay's sensor gives (default: the full logged state)


@dataclass
class SceneScore:
    """One replayed log: per step, the ADE [m] of the method and of constant velocity for each
    vehicle in the game (other than the robot) whose logged future covers the horizon."""

    recording: Recording
    ade: list[list[float]]
    ade_cv: list[list[float]]
    step_ms: list[float]
    games: int
    failed: int
    vehicles: int  # distinct vehicles that were in the game at some step
    speed_error_final: list[float]  # relative, of the vehicles whose desired speed the log has
    snapshots: list  # (k, in-game ids, prediction (M, N, 4)) at a few steps, for the figure
    near: list[list[bool]] | None = None  # per scored pair of ade: another vehicle within NEAR_M
    # per scored pair of ade: the ADE of the fading-acceleration lane keeper alone (a reference)
    ade_fading: list[list[float]] | None = None
    step_causes: list[str] | None = None  # per step, `step_cause`'s name for it
    control_ms: list[float] | None = None  # per step, from the observation to its control


# what may make a step long, most telling first: `step_cause` names each step by the first that holds
STEP_CAUSES = ("first steps", "vehicles entered or left the game", "a game unsolved or failed",
               "the plan unsolved", "ordinary")


def step_cause(before: list, out) -> str:
    """Which of STEP_CAUSES holds of the step whose output is `out` (before: the outputs of the
    steps before it, the last two at least). A scene's first two steps, and the two from a
    change of the game's vehicles, start its games anew: the first has no update, the second's
    games have no warm start (and a new vehicle's belief is the prior's)."""
    if len(before) < 2:
        return STEP_CAUSES[0]
    if tuple(out.in_game) != tuple(before[-1].in_game) or tuple(before[-1].in_game) != tuple(before[-2].in_game):
        return STEP_CAUSES[1]
    if out.unsolved or out.failed:
        return STEP_CAUSES[2]
    return STEP_CAUSES[3] if str(out.plan_status) != "solved" else STEP_CAUSES[4]


NEAR_M = 6.6  # [m] another vehicle this near is in the interaction zone (eta (r + r) at 1.1 m radii)


def score(rec: Recording, outputs: list, n_knots: int, dt: float, bounds: Bounds = Bounds()
          ) -> tuple[list[list[float]], list[list[float]], list[list[bool]], list[list[float]]]:
    """(ADE of the predictions, ADE of constant velocity, whether another vehicle was within
    NEAR_M, ADE of the fading-acceleration lane keeper alone) per step: the mean over knots
    1..N-1 of the position error against the log, for the same vehicles and times."""
    ade, cv, near, fading = [], [], [], []
    window = int(round(ACCEL_WINDOW_S / dt))
    for k, out in enumerate(outputs):
        a, c, n, f = [], [], [], []
        if k + n_knots - 1 < len(rec.t):
            for row, vid in enumerate(out.in_game[1:], start=1):
                future = [rec.state(k + j, vid) for j in range(1, n_knots)]
                if any(f is None for f in future):
                    continue
                future = np.stack(future)[:, :2]
                a.append(float(np.mean(np.linalg.norm(out.prediction[row, 1:, :2] - future, axis=-1))))
                now = rec.state(k, vid)
                straight = constant_velocity_predictions(now[None], n_knots, dt)[0, 1:, :2]
                c.append(float(np.mean(np.linalg.norm(straight - future, axis=-1))))
                n.append(_nearest_other(rec, k, vid) < NEAR_M)
                line = _fading_line(rec, k, vid, window, n_knots, dt, bounds)
                f.append(float(np.mean(np.linalg.norm(line - future, axis=-1))))
        ade.append(a)
        cv.append(c)
        near.append(n)
        fading.append(f)
    return ade, cv, near, fading


def _fading_line(rec: Recording, k: int, vid: str, window: int, n_knots: int, dt: float, b: Bounds) -> np.ndarray:
    """The fading-acceleration lane keeper's positions (N-1, 2) at knots 1..N-1 from step k, as
    the tracked coordinator predicts them from the speeds it has seen over the last `window` steps."""
    seen = [(rec.t[j], rec.state(j, vid)[3]) for j in range(max(0, k - window), k + 1) if rec.state(j, vid) is not None]
    return fading_lines(rec.state(k, vid)[None], [seen], b, n_knots, dt)[0, 1:, :2]


def _nearest_other(rec: Recording, k: int, vid: str) -> float:
    me = rec.state(k, vid)[:2]
    d = [np.linalg.norm(rec.state(k, o)[:2] - me) for o in rec.ids[k] if o != vid and rec.state(k, o) is not None]
    return float(min(d, default=np.inf))


def replay_recording(infra: Infrastructure, scene: SceneConfig, rec: Recording, method: str, name: str,
                     pipeline: bool = False, sensing: Sensing | None = None) -> SceneScore:
    outputs = []
    tc = TrackedCoordinator(replace(scene, robot=replace(scene.robot, id=rec.robot)), method, infra.dispatcher.solve,
                            pipeline=pipeline)
    world = LogWorld(rec, scene.radius, sensing or Sensing())
    run_lockstep(infra.session, infra.namespace, name, tc, world, len(rec.t) - 1, outputs.append)
    ade, cv, near, fading = score(rec, outputs, scene.n_knots, scene.dt, scene.spec(1).bounds)
    errs = [abs(tc.store[v][0][0] - rec.desired_speed[v]) / rec.desired_speed[v]
            for v in tc.store if v in rec.desired_speed and rec.desired_speed[v] > 0]
    in_game = {v for o in outputs for v in o.in_game[1:]}
    picks = sorted({0, len(outputs) // 3, 2 * len(outputs) // 3}) if outputs else []
    snaps = [(k, outputs[k].in_game, outputs[k].prediction) for k in picks]
    return SceneScore(rec, ade, cv, [1e3 * o.step_time_s for o in outputs], sum(o.games for o in outputs),
                      sum(o.failed for o in outputs), len(in_game), errs, snaps, near, fading,
                      [step_cause(outputs[max(0, k - 2):k], o) for k, o in enumerate(outputs)],
                      [1e3 * o.control_latency_s for o in outputs])


def run_replay(cfg: ReplayConfig, progress=None) -> tuple[dict, list[SceneScore]]:
    scene = load_scene(cfg.scene_file)
    if cfg.prediction is not None:
        scene = replace(scene, prediction=cfg.prediction)
    if cfg.game_prediction is not None:
        scene = replace(scene, game_prediction=cfg.game_prediction)
    files = [f for p in cfg.logs for f in log_files(p)]
    logs = [read_log(f) for f in files]
    for log in logs:  # every log on the scene's road, before any is replayed
        check_fits(log, scene.spec(1).road, scene.name)
    scores = []
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect, cfg.config_file) as infra:
        if cfg.method in ("lucidgames", "robust"):
            infra.require_workers()
        for i, (f, log) in enumerate(zip(files, logs)):
            rec = record(log, cfg.robot or scene.robot.id or log.first_id, scene.dt)
            if len(rec.t) < 2:
                continue
            base = cfg.sensing or Sensing()
            sensing = replace(base, seed=base.seed + i)  # each log its own draws
            scores.append(replay_recording(infra, scene, rec, cfg.method, f"replay-{i}", cfg.pipeline, sensing))
            if progress:
                progress(os.path.basename(f))
    return summarise(cfg, files, scores, scene), scores


def _stats(a: np.ndarray) -> dict:
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)) if a.size else None, "mean": float(np.mean(a)) if a.size else None}


def _by_cause(scores: list[SceneScore]) -> dict:
    """Per STEP_CAUSES entry that any step has: its steps and their time's p50, p99, max [ms]."""
    out = {}
    for cause in STEP_CAUSES:
        ms = np.array([v for s in scores for v, c in zip(s.step_ms, s.step_causes or ()) if c == cause])
        if ms.size:
            out[cause] = {"steps": int(ms.size), "p50": float(np.percentile(ms, 50)),
                          "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}
    return out


def _percentiles(ms: np.ndarray) -> dict:
    """p50, p99 and max [ms] of `ms`, None each for none."""
    values = np.percentile(ms, [50, 99, 100]) if ms.size else [None] * 3
    return {k: None if v is None else float(v) for k, v in zip(("p50", "p99", "max"), values)}


def summarise(cfg: ReplayConfig, files: list[str], scores: list[SceneScore], scene: SceneConfig) -> dict:
    flat = lambda rows: np.array([v for r in rows for v in r], float)  # noqa: E731
    ade = flat([r for s in scores for r in s.ade])
    cv = flat([r for s in scores for r in s.ade_cv])
    fa = flat([r for s in scores for r in (s.ade_fading or [])])
    steps = np.array([v for s in scores for v in s.step_ms])
    T = max((len(s.ade) for s in scores), default=0)
    by_t = {"t": [round(k * scene.dt, 6) for k in range(T)], cfg.method: [], "constant-velocity": []}
    for k in range(T):
        for key, arr in ((cfg.method, "ade"), ("constant-velocity", "ade_cv")):
            vals = flat([getattr(s, arr)[k] for s in scores if k < len(s.ade)])
            by_t[key].append(float(np.median(vals)) if vals.size else None)
    speed = flat([s.speed_error_final for s in scores])
    near = np.array([v for s in scores for r in (s.near or []) for v in r], bool)
    at = {}
    for sec in (1, 3, 6, 9):
        k = int(round(sec / scene.dt))
        if k < T:
            at[str(sec)] = {key: by_t[key][k] for key in (cfg.method, "constant-velocity")}
    zone = {}
    if near.size == ade.size:
        for name, mask in (("near", near), ("apart", ~near)):
            zone[name] = {"scored": int(mask.sum()), cfg.method: _stats(ade[mask]), "constant-velocity": _stats(cv[mask])}
    return {
        "replay": {"logs": len(files), "vehicles": int(sum(s.vehicles for s in scores)), "steps": int(steps.size),
                   "scored": int(ade.size), "scene": scene.name, "method": cfg.method,
                   "prediction": scene.prediction, "game_prediction": scene.game_prediction},
        "ade_m": {cfg.method: _stats(ade), "constant-velocity": _stats(cv),
                  # a reference, not a method: the mixture's fading-acceleration hypothesis alone
                  "fading-acceleration": _stats(fa)},
        "ade_by_time": by_t,
        "ade_at_s": at,  # the median ADE at 1, 3, 6, 9 s into the scenes
        f"ade_by_zone_{NEAR_M:g}m": zone,  # another vehicle within NEAR_M, or not
        "desired_speed_rel_error_final": {"median": _stats(speed)["median"]},
        "step_ms": _percentiles(steps),
        # the robot's latency, from the observation's arrival to its control
        "control_ms": _percentiles(np.array([v for s in scores for v in (s.control_ms or ())])),
        "step_ms_by_cause": _by_cause(scores),
        "games": {"solved": int(sum(s.games - s.failed for s in scores)), "failed": int(sum(s.failed for s in scores))},
    }


def write_replay_report(summary: dict, scores: list[SceneScore], out: str, spec) -> None:
    """report.md and figures (ADE over time for both methods; trajectories with predictions on
    the road of `spec`, the scene's GameSpec)."""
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
    if scores:
        fig = trajectory_figure(scores[0], spec)
        fig.savefig(os.path.join(out, "trajectories.png"), dpi=110)
        plt.close(fig)
    a = summary["ade_m"]
    lines = ["# Replay", "", f"{summary['replay']['logs']} log(s), {summary['replay']['vehicles']} vehicles in games, "
             f"{summary['replay']['steps']} steps, scene `{summary['replay']['scene']}`.", "",
             "| method | median ADE [m] | mean ADE [m] |", "| --- | --- | --- |"]
    for key in (m, "constant-velocity"):
        lines.append(f"| {key} | {a[key]['median']} | {a[key]['mean']} |")
    if a.get("fading-acceleration", {}).get("median") is not None:
        fa = a["fading-acceleration"]
        lines.append(f"| (reference: the fading-acceleration hypothesis alone) | {fa['median']} | {fa['mean']} |")
    s, c = summary["step_ms"], summary["control_ms"]
    lines += ["", f"Step time p50 {s['p50']} ms, p99 {s['p99']} ms, max {s['max']} ms (observation to control: "
              f"p50 {c['p50']} ms, p99 {c['p99']} ms, max {c['max']} ms); games solved "
              f"{summary['games']['solved']}, failed {summary['games']['failed']}; final desired-speed error "
              f"(median, relative) {summary['desired_speed_rel_error_final']['median']}.", "",
              "| step | steps | p50 [ms] | p99 [ms] | max [ms] |", "| --- | --- | --- | --- | --- |",
              *[f"| {c} | {v['steps']} | {v['p50']:.0f} | {v['p99']:.0f} | {v['max']:.0f} |"
                for c, v in summary.get("step_ms_by_cause", {}).items()], "",
              "![ADE over time](ade_over_time.png)", "", "![trajectories](trajectories.png)", ""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))


def trajectory_figure(score: SceneScore, spec):
    """The first log's vehicles as logged on the scene's road (`spec`, a GameSpec), each
    labelled with its id, and the game's predictions at a few steps."""
    import matplotlib.pyplot as plt

    from lucidgames.services.tools.plotting import draw_road

    rec = score.recording
    fig, ax = plt.subplots(figsize=(11, 3.8))
    tracks = {}
    for vid in sorted({v for ids in rec.ids for v in ids}):
        tracks[vid] = np.array([rec.state(k, vid)[:2] for k in range(len(rec.t)) if rec.state(k, vid) is not None])
    allx = np.concatenate([p[:, 0] for p in tracks.values()])
    draw_road(ax, spec, float(allx.min()) - 5.0, float(allx.max()) + 40.0)
    for vid, pts in tracks.items():
        robot = vid == rec.robot
        ax.plot(pts[:, 0], pts[:, 1], color="k" if robot else "tab:gray", lw=1.5 if robot else 1,
                label="logged (robot black)" if robot else None)
        ax.annotate(f"{vid} (robot)" if robot else vid, pts[-1], xytext=(3, 3), textcoords="offset points", fontsize=7)
    for n, (k, ids, X) in enumerate(score.snapshots or []):
        for row in range(1, len(ids)):
            ax.plot(X[row, :, 0], X[row, :, 1], color=f"C{n + 1}", lw=2, label=f"prediction at {rec.t[k] - rec.t[0]:.1f} s"
                    if row == 1 else None)
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8); ax.grid(alpha=0.3)
    ax.set_title(f"{rec.log}: logged and predicted, 3 s ahead (y stretched: axes not to scale)")
    fig.tight_layout()
    return fig
