"""`lucidgames fit-mixture`: the mixture's constants chosen on calibration traffic and reported
on traffic never used for a choice.

The mixture's weights change only what is published: the game, its belief and the robot's plan
do not see them. So each log is replayed once through the real coordinator over Zenoh (as
`lucidgames replay` does, lock-step) with a mixture that records every call made of it; any
other mixture's predictions are then those calls played again on it, which is exact and fast.
Each candidate is scored by `lucidgames replay`'s measure (the median 3 s ADE over the vehicles
in the game and the steps whose future the log covers), beside each of its own hypotheses alone
on the same vehicles and times. The rule: the candidate whose worst calibration dataset is
nearest its best single hypothesis (the mixture should never lose to its parts), ties broken by
the mean log ratio to constant velocity.
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass, replace

import numpy as np

from lucidgames.services.coordinator.tracking import TrackedCoordinator
from lucidgames.services.estimation.hypotheses import HYPOTHESES, DriverMixture, MixtureOptions
from lucidgames.services.scene.scene_file import SceneConfig, load_scene
from lucidgames.services.sim.episode import Infrastructure, run_lockstep
from lucidgames.services.tools.replay import LogWorld
from lucidgames.services.tools.replay_log import Recording, check_fits, log_files, read_log, record

# the candidates, a grid per loss: learning rates [1 / s, 1 / (m^2 s) with the squared loss],
# share times [s], prior weights of the fading acceleration, the log loss' floors [m^2]
GRID = ({"loss": ("log",), "loss_floor_m2": (1e-5, 1e-4, 1e-3), "learning_rate": (1.0, 3.0, 10.0, 30.0),
         "share_time_s": (5.0, 10.0, 30.0), "prior_acceleration": (0.5, 0.9)},
        {"loss": ("squared",), "learning_rate": (3.0, 10.0, 30.0, 100.0, 300.0, 1000.0),
         "share_time_s": (2.0, 5.0, 10.0, 30.0), "prior_acceleration": (0.5, 0.9)})
STEP = ("step",)  # a call marker: the step's output is complete


class RecordingMixture(DriverMixture):
    """A mixture that keeps every call made of it, in order."""

    def __init__(self, dt: float, options: MixtureOptions = MixtureOptions()):
        super().__init__(dt, options)
        self.calls: list[tuple] = []

    def observe(self, vid, t, position):
        self.calls.append(("observe", vid, float(t), np.asarray(position, float).copy()))
        return super().observe(vid, t, position)

    def remember(self, vid, t, predictions):
        P = {h: np.asarray(v, float).copy() for h, v in predictions.items()}
        self.calls.append(("remember", vid, float(t), P))
        return super().remember(vid, t, predictions)

    def forget(self, vid):
        self.calls.append(("forget", vid))
        return super().forget(vid)

    def blend(self, vid, trajectories):
        self.calls.append(("blend", vid, {h: np.asarray(v, float).copy() for h, v in trajectories.items()}))
        return super().blend(vid, trajectories)


@dataclass
class Recorded:
    """One log's replay: the recording, the coordinator's outputs and the mixture's calls."""

    recording: Recording
    outputs: list
    calls: list
    futures: list | None = None  # `scored_futures`, once computed


def record_log(infra: Infrastructure, scene: SceneConfig, rec: Recording, name: str) -> Recorded:
    tc = TrackedCoordinator(replace(scene, robot=replace(scene.robot, id=rec.robot), prediction="mixture"),
                            "lucidgames", infra.dispatcher.solve)
    tc.mixture = RecordingMixture(scene.dt, tc.mixture.options)
    outputs = []

    def stepped(out):
        outputs.append(out)
        tc.mixture.calls.append(STEP)

    run_lockstep(infra.session, infra.namespace, name, tc, LogWorld(rec, scene.radius), len(rec.t) - 1, stepped)
    return Recorded(rec, outputs, tc.mixture.calls)


def predictions(r: Recorded, dt: float, options: MixtureOptions | None = None, alone: str | None = None) -> list:
    """The outputs with each blended row replaced: by the mixture of `options` played on the
    recorded calls, or by hypothesis `alone`'s trajectory."""
    mix = DriverMixture(dt, options or MixtureOptions())
    preds = [o.prediction.copy() for o in r.outputs]
    k = 0
    for c in r.calls:
        if c == STEP:  # equal, not identical, once the calls were pickled
            k += 1
        elif c[0] == "observe":
            mix.observe(c[1], c[2], c[3])
        elif c[0] == "remember":
            mix.remember(c[1], c[2], c[3])
        elif c[0] == "forget":
            mix.forget(c[1])
        elif k < len(preds):  # a blend, for the output being built
            out = r.outputs[k]
            row = out.in_game.index(c[1])
            preds[k][row] = c[2][alone] if alone is not None else mix.blend(c[1], c[2])
    return [replace(o, prediction=p) for o, p in zip(r.outputs, preds)]


def scored_futures(r: Recorded, scene: SceneConfig) -> list[tuple[int, int, np.ndarray]]:
    """(step, row, logged positions (N-1, 2) at knots 1..N-1) of every pair `replay.score`
    scores: a vehicle in the game, not the robot, whose logged future covers the horizon."""
    if r.futures is None:
        rec, n = r.recording, scene.n_knots
        r.futures = []
        for k, out in enumerate(r.outputs):
            if k + n - 1 >= len(rec.t):
                continue
            for row, vid in enumerate(out.in_game[1:], start=1):
                future = [rec.state(k + j, vid) for j in range(1, n)]
                if all(f is not None for f in future):
                    r.futures.append((k, row, np.stack(future)[:, :2]))
    return r.futures


def median_ade(recs: list[Recorded], scene: SceneConfig, **kw) -> float:
    """The median 3 s ADE [m] over the scored pairs of every log, as `replay.score` measures it."""
    ade = []
    for r in recs:
        preds = predictions(r, scene.dt, **kw)
        ade += [float(np.mean(np.linalg.norm(preds[k].prediction[row, 1:, :2] - fut, axis=-1)))
                for k, row, fut in scored_futures(r, scene)]
    return float(np.median(ade))


def dataset_scores(recs: list[Recorded], scene: SceneConfig, options: MixtureOptions) -> dict:
    """Median 3 s ADE [m] of the mixture and of each hypothesis alone."""
    out = {"mixture": median_ade(recs, scene, options=options)}
    for h in HYPOTHESES:
        out[h] = median_ade(recs, scene, alone=h)
    return out


def _grids(grid) -> list[dict]:
    return [grid] if isinstance(grid, dict) else list(grid)


def grid_names(grid) -> list[str]:
    """The options a grid (a dict of values per option, or a sequence of such) varies."""
    return list(dict.fromkeys(n for g in _grids(grid) for n in g))


def candidates(grid=GRID) -> list[MixtureOptions]:
    """Every combination of each grid's values, the other options at their defaults."""
    out = []
    for g in _grids(grid):
        names = list(g)
        out += [replace(MixtureOptions(), **dict(zip(names, v))) for v in itertools.product(*(g[n] for n in names))]
    return out


def rank(cal: dict[str, dict]) -> tuple[float, float]:
    """(the worst calibration dataset's ratio to its best single hypothesis, the mean log ratio
    to constant velocity): smaller is better, in that order."""
    worst = max(s["mixture"] / min(s[h] for h in HYPOTHESES) for s in cal.values())
    return worst, float(np.mean([np.log(s["mixture"] / s["constant-velocity"]) for s in cal.values()]))


@dataclass(frozen=True)
class FitConfig:
    calibration: tuple[str, ...]  # folders of logs with their scene.toml, one dataset each
    held_out: tuple[str, ...]
    workers: int = 2
    namespace: str = "lucidfit"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7452",)
    connect: tuple[str, ...] = ()
    config_file: str | None = None

    def __post_init__(self):
        both = {os.path.realpath(p) for p in self.calibration} & {os.path.realpath(p) for p in self.held_out}
        if both:
            raise ValueError(f"fit-mixture: {sorted(both)} both calibration and held out")
        if not self.calibration or not self.held_out:
            raise ValueError("fit-mixture: need calibration and held-out datasets")


def _record_dataset(infra: Infrastructure, folder: str, progress=None) -> tuple[SceneConfig, list[Recorded]]:
    scene = load_scene(os.path.join(folder, "scene.toml"))
    files = log_files(folder)
    logs = [read_log(f) for f in files]
    for log in logs:
        check_fits(log, scene.spec(1).road, scene.name)
    out = []
    for i, log in enumerate(logs):
        rec = record(log, scene.robot.id or log.first_id, scene.dt)
        if len(rec.t) >= 2:
            out.append(record_log(infra, scene, rec, f"fit-{i}"))
        if progress:
            progress(f"{os.path.basename(folder)}/{os.path.basename(files[i])}")
    return scene, out


def record_datasets(cfg: FitConfig, progress=None) -> dict[str, tuple[SceneConfig, list[Recorded]]]:
    """Every dataset replayed once, by folder."""
    data = {}
    with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect, cfg.config_file) as infra:
        infra.require_workers()
        for folder in cfg.calibration + cfg.held_out:
            data[folder] = _record_dataset(infra, folder, progress)
    return data


def choose(cfg: FitConfig, data: dict, grid=GRID) -> dict:
    """The choice on the calibration datasets, and every dataset's figures with it and with
    the current default, as a JSON-ready map."""
    parts = {f: {h: median_ade(recs, scene, alone=h) for h in HYPOTHESES} for f, (scene, recs) in data.items()}
    table = []
    for opts in candidates(grid):
        cal = {f: {"mixture": median_ade(data[f][1], data[f][0], options=opts), **parts[f]} for f in cfg.calibration}
        table.append((opts, cal))
    chosen, cal = min(table, key=lambda t: rank(t[1]))

    def report(opts):
        rows = {}
        for f, (scene, recs) in data.items():
            s = {"mixture": median_ade(recs, scene, options=opts), **parts[f]}
            rows[os.path.basename(os.path.normpath(f))] = {
                "set": "calibration" if f in cfg.calibration else "held out",
                "scored": sum(len(scored_futures(r, scene)) for r in recs),
                **{k: round(v, 5) for k, v in s.items()},
                "ratio_to_constant_velocity": round(s["mixture"] / s["constant-velocity"], 4),
                "ratio_to_best_hypothesis": round(s["mixture"] / min(s[h] for h in HYPOTHESES), 4)}
        return rows

    default, names = MixtureOptions(), grid_names(grid)
    return {"chosen": {k: getattr(chosen, k) for k in names}, "rank": list(rank(cal)), "candidates": len(table),
            "grid": _grids(grid), "datasets": report(chosen),
            "default": {k: getattr(default, k) for k in names}, "default_datasets": report(default),
            "table": [{**{k: getattr(o, k) for k in names}, "rank": list(rank(c))} for o, c in table]}


def write_fit(result: dict, out: str) -> None:
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "fit.json"), "w") as f:
        json.dump(result, f, indent=1)
