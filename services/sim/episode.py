"""One closed-loop episode on Zenoh: simulator, coordinator and (optionally) local workers.

This is what `lucidgames run` does; the Monte Carlo evaluation calls it too.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.secure import pick_identity, read_identities
from lucidgames.protocol.session import make_config, open_checked
from lucidgames.protocol.game import PARAM_NAMES

from lucidgames.services.coordinator.core import CoordinatorCore, StepOutput
from lucidgames.services.coordinator.service import serving
from lucidgames.services.coordinator.state import DEADLINE_SHARE
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.dispatch.report import DispatchOptions
from lucidgames.services.dispatch.pool import WorkerPool
from lucidgames.services.estimation.estimator import PAPER_FILTER, EstimatorOptions
from lucidgames.services.estimation.settings import apply_settings
from lucidgames.services.scene.scenarios import make_scenario, sample_scene
from lucidgames.services.scene.scene_file import SceneConfig, load_scene
from lucidgames.services.sim.simulator import PAPER_WORLD, SimulatorService, World, WorldOptions


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    scenario: str = "merging"
    players: int = 3
    method: str = "robust"
    seed: int = 0
    duration_s: float = 8.0
    workers: int = 2
    namespace: str = "lucid"
    scene: str = "demo"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    worker_wait_s: float = 60.0
    world: str = PAPER_WORLD  # how the simulated drivers act (services.sim.simulator.WORLDS)
    scene_file: str | None = None  # a user's scene (services.scene.scene_file); the scenario, players: ignored
    # [s] a control by then each step, from what has arrived (None: wait for every game, lock-step,
    # or with realtime and follow_sensor a share of the observed period, as `coordinator` does)
    deadline_s: float | None = None
    follow_sensor: bool = True
    secure: str | None = None  # a certificate directory (protocol.secure): TLS through a secured router
    # the next step's estimator games solved while the world moves on (services.coordinator.games);
    # None: with realtime only (in lock-step the next observation never waits for them)
    pipeline: bool | None = None
    # the world publishes an observation every knot of wall time, whether or not the control
    # came (a robot's sensor), instead of waiting for it (lock-step)
    realtime: bool = False
    # estimator settings by name over the scenario's or the scene file's (services.estimation.settings)
    estimator: tuple[tuple[str, object], ...] = ()
    # what the world observes of the others (services.sim.simulator.WorldOptions)
    observe: str = "full"
    position_noise_m: float | None = None

    @property
    def deadline(self) -> dict:
        """The coordinator core's deadline options."""
        if self.deadline_s is None and self.realtime and self.follow_sensor:
            return {"deadline_s": None, "deadline_share": DEADLINE_SHARE}
        return {"deadline_s": self.deadline_s}

    @property
    def solves_ahead(self) -> bool:
        return self.realtime if self.pipeline is None else self.pipeline


@dataclass
class Episode:
    config: EpisodeConfig
    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    outputs: list[StepOutput] = field(default_factory=list)
    truth: list[dict] = field(default_factory=list)
    theta_true: np.ndarray | None = None
    spec: object = None


def _worker_endpoint(listen: tuple[str, ...], connect: tuple[str, ...]) -> list[str]:
    if connect:
        return list(connect)
    ep = listen[0] if listen else "tcp/127.0.0.1:7447"
    return [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")]


def prediction_errors(outputs: list[StepOutput], truth: list[dict], n_knots: int) -> list[float | None]:
    """Mean l2 distance over agents and knots 1..N-1 between the prediction made at step t and
    the true positions at t+1..t+N-1 (the paper's ground-truth trajectory: an observation's
    noise, which no predictor removes, is not scored); None while that future is not known."""
    true = {r["step"]: r["x"] for r in truth}
    out = []
    for o in outputs:
        fut = [true.get(o.step + k) for k in range(1, n_knots)]
        if any(f is None for f in fut):
            out.append(None)
            continue
        actual = np.stack([f[1:, :2] for f in fut], 1)  # (A, N-1, 2)
        pred = o.prediction[1:, 1:, :2]
        out.append(float(np.mean(np.linalg.norm(pred - actual, axis=-1))))
    return out


class Infrastructure:
    """A hosting Zenoh session, a dispatcher and (optionally) local workers, to run one or
    many episodes on. Close it (or use `with`). `scene`: whose games the workers are sent."""

    def __init__(self, workers: int, namespace: str, listen=(), connect=(), config_file=None,
                 wait_s: float = 60.0, secure: str | None = None, scene: str = keys.DEFAULT_SCENE):
        self.namespace = namespace

        def session(role: str):
            return open_checked(make_config(list(connect), list(listen), config_file, host=True,
                                            secure=None if secure is None else (secure, role, namespace)),
                                namespace, list(connect), secure is not None)

        # secured, the scene's own coordinator certificate where one was made, and the first
        # per-worker certificate for the local workers where those were
        coordinator, worker = "coordinator", None
        if secure is not None:
            coordinator = pick_identity(secure, "coordinator", scene=scene)
            worker = (read_identities(secure)["workers"] or [None])[0]
        self.session = session(coordinator)
        # secured, the world is a sensor on a certificate of its own; else it shares the session
        self.world_session = session("sensor") if secure else self.session
        self.pool = None
        self.dispatcher = None
        try:
            if workers > 0:
                self.pool = WorkerPool(workers, namespace, connect=_worker_endpoint(tuple(listen), tuple(connect)),
                                       config=config_file, secure=secure, identity=worker)
            self.dispatcher = Dispatcher(self.session, namespace, DispatchOptions(), requester=scene)
            self.workers, self.wait_s = workers, wait_s
        except BaseException:
            self.close()
            raise

    def require_workers(self) -> None:
        if not self.dispatcher.wait_for_workers(max(1, self.workers), self.wait_s):
            raise RuntimeError(f"no worker joined namespace {self.namespace!r} within {self.wait_s} s")

    def close(self) -> None:
        if self.dispatcher is not None:
            self.dispatcher.close()
        if self.pool is not None:
            self.pool.stop()
        if self.world_session is not self.session:
            self.world_session.close()
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_episode(cfg: EpisodeConfig, progress_factory=None, infra: Infrastructure | None = None,
                on_step=None) -> Episode:
    """One episode; on `infra` if given (its namespace is used), else on infrastructure of its
    own. `on_step(StepOutput)` hears of each step as it is taken."""
    if infra is None:
        with Infrastructure(cfg.workers, cfg.namespace, cfg.listen, cfg.connect, cfg.config_file,
                            cfg.worker_wait_s, cfg.secure, cfg.scene) as own:
            return run_episode(cfg, progress_factory, own, on_step)
    sc, core_options = episode_scenario(cfg.scenario, cfg.players, cfg.seed, cfg.scene_file, cfg.observe)
    if cfg.estimator:
        core_options["estimator"] = apply_settings(core_options.get("estimator", EstimatorOptions()), cfg.estimator)
    spec = sc.spec
    steps = int(round(cfg.duration_s / spec.dt))
    ep = Episode(cfg, theta_true=sc.theta, spec=spec)
    session, disp, ns = infra.session, infra.dispatcher, infra.namespace
    if cfg.method in ("lucidgames", "robust"):
        infra.require_workers()
    reports = []

    def solve_batch(jobs, deadline=None, urgent=False):
        rep = disp.solve(jobs, deadline=deadline, urgent=urgent)
        reports.append(rep)  # from the step's thread and a pending batch's: a list's append is atomic
        return rep

    core = CoordinatorCore(spec, sc.theta[0], cfg.method, solve_batch, theta_true=sc.theta, **cfg.deadline,
                           pipeline=cfg.solves_ahead, lead=cfg.realtime, **core_options)
    world = World(sc, cfg.seed, WorldOptions(world=cfg.world, observe=cfg.observe, position_noise_m=cfg.position_noise_m))
    def stepped(out):
        ep.outputs.append(out)
        if on_step is not None:
            on_step(out)

    sim = run_lockstep(session, ns, cfg.scene, core, world, steps, stepped, progress_factory,
                       world_session=infra.world_session, period_s=spec.dt if cfg.realtime else None)
    ep.truth = sim.truth
    _finish(ep, reports, sim.missed_controls, sim.braked)
    return ep


def run_lockstep(session: zenoh.Session, ns: str, scene: str, core: CoordinatorCore, world, steps: int,
                 on_step, progress_factory=None, world_session: zenoh.Session | None = None,
                 period_s: float | None = None) -> SimulatorService:
    """The coordinator service and a world (simulated, or a replayed log) in lock-step over
    Zenoh for `steps` steps, or with an observation every `period_s` of wall time; returns the
    finished simulator service (its truth and counts)."""
    with serving(session, ns, scene, core, on_step=on_step):
        sim = SimulatorService(world_session or session, ns, scene, world)
        time.sleep(0.05)  # the coordinator's subscriber is declared; let routes settle
        bar = progress_factory(steps) if progress_factory else None
        try:
            sim.run(steps, progress=(lambda: bar.update(1)) if bar else None, period_s=period_s)
        finally:
            if bar:
                bar.close()
            sim.close()
    return sim


# a state tracked from noisy positions may start a car a little past a road edge, where no
# game is feasible (GameProblem.relaxation); as long a recovery as a scene file's
POSITION_RECOVERY_KNOTS = SceneConfig.recovery_knots


def episode_scenario(scenario: str, players: int, seed: int, scene_file: str | None = None, observe: str = "full"):
    """(the sampled start, the coordinator's options for it): a built-in scenario, or a start
    sampled over a user's scene file, whose estimator and first-observation prior the
    coordinator takes. A built-in scenario whose others are `observe`d by position alone
    gets the paper's filter, and games that let a tracked car start past a road edge
    (`POSITION_RECOVERY_KNOTS`)."""
    if scene_file is None:
        sc = make_scenario(scenario, players, seed)
        if observe != "positions":
            return sc, {}
        return replace(sc, spec=replace(sc.spec, recovery_knots=POSITION_RECOVERY_KNOTS)), {"estimator": PAPER_FILTER}
    scene = load_scene(scene_file)
    return sample_scene(scene, seed), {"estimator": scene.estimator, "initial": scene.initial}


def _finish(ep: Episode, reports, missed: int, braked: int = 0) -> None:
    spec, cfg = ep.spec, ep.config
    errs = prediction_errors(ep.outputs, ep.truth, spec.n_knots)
    truth_by_step = {r["step"]: r for r in ep.truth}
    theta_true = ep.theta_true[1:].ravel().tolist()
    names = [f"agent{a}.{n}" for a in range(1, spec.n_players) for n in PARAM_NAMES]
    for o, e in zip(ep.outputs, errs):
        b = o.belief
        tr = truth_by_step.get(o.step)
        ep.rows.append({
            "step": o.step, "t": o.t, "theta_true": theta_true, "param_names": names,
            "belief_mean": None if b is None else b.mean.tolist(),
            "belief_cov": None if b is None else b.cov.tolist(),
            "step_time_s": o.step_time_s, "prediction_error_m": e,
            "min_clearance_m": None if tr is None else tr["clearance"],
            "u": o.u.tolist(), "plan_status": o.plan_status, "robust_fallback": o.robust_fallback,
            "stuck_fallback": o.stuck_fallback, "reselected": o.reselected,
            "games": o.games, "redispatched": o.redispatched, "failed": o.failed,
            "robot_speed_mps": None if tr is None else float(tr["x"][0, 3]),
        })
    clear = [r["clearance"] for r in ep.truth]
    st = [o.step_time_s for o in ep.outputs]
    ep.summary = {
        "scenario": cfg.scenario, "players": cfg.players, "method": cfg.method, "seed": cfg.seed, "world": cfg.world,
        "steps": len(ep.outputs), "duration_s": cfg.duration_s,
        "games": int(sum(o.games for o in ep.outputs)),
        "redispatched": int(sum(o.redispatched for o in ep.outputs)),
        "failed": int(sum(o.failed for o in ep.outputs)),
        "unsolved_games": int(sum(o.unsolved for o in ep.outputs)),  # answered without converging
        "fallbacks": int(sum(bool(o.fallback) for o in ep.outputs)),  # steps not steered by their own plan
        "plan_not_solved": int(sum(o.plan_status != "solved" for o in ep.outputs)),
        "robust_fallbacks": int(sum(o.robust_fallback for o in ep.outputs)),
        "stuck_fallbacks": int(sum(o.stuck_fallback for o in ep.outputs)),
        "plan_reselections": int(sum(o.reselected for o in ep.outputs)),
        "missed_controls": missed,
        "robot_braked": braked,  # missed controls the robot answered by braking (no fresh plan)
        "rejected_answers": int(sum(getattr(r, "rejected", 0) for r in reports)),  # failed their check
        "late_games": int(sum(o.late for o in ep.outputs)),  # missed a step's deadline
        # steps in which the robot overlaps an agent (what the robot's method answers for),
        # and steps in which two agents overlap (the simulated drivers' own doing)
        "collisions": int(sum(c < 0 for c in clear)),
        "agent_collisions": int(sum(r["agent_clearance"] < 0 for r in ep.truth)),
        "min_clearance_m": float(min(clear)) if clear else None,
        "step_mean_ms": 1e3 * float(np.mean(st)) if st else None,
        "step_std_ms": 1e3 * float(np.std(st)) if st else None,
        "progress_m": float(ep.truth[-1]["x"][0, 0] - ep.truth[0]["x"][0, 0]) if ep.truth else 0.0,
        "off_road_m": _off_road(spec, ep.truth),
        # the estimator's updates: landed steps late (a batch slower than the sensor), and skipped
        "updates_late": int(sum(o.update.startswith("done late") for o in ep.outputs)),
        "updates_skipped": int(sum(o.update.startswith(("skipped", "deferred")) for o in ep.outputs)),
    }
    if ep.outputs and ep.outputs[0].belief is not None:
        first, last = ep.outputs[0].belief.mean, ep.outputs[-1].belief.mean
        tt = ep.theta_true[1:].ravel()
        ep.summary["initial_rel_error"] = relative_errors(first, tt, spec.road.lane_width)
        ep.summary["final_rel_error"] = relative_errors(last, tt, spec.road.lane_width)


def _off_road(spec, truth: list[dict]) -> float | None:
    """[m] how far the robot's disk came past a road edge at its worst (negative: how near it came)."""
    if not truth:
        return None
    robot = np.array([r["x"][0] for r in truth])
    low, _ = spec.road.lower(robot[:, 0])
    r = spec.radii[0]
    return float(np.max(np.maximum(low - (robot[:, 1] - r), robot[:, 1] + r - spec.road.y_max)))


def relative_errors(mean: np.ndarray, true: np.ndarray, lane_width: float) -> dict:
    """Per parameter kind, the mean over agents of |estimate - true| / |true| (lane: / lane width)."""
    m, t = np.asarray(mean).reshape(-1, 3), np.asarray(true).reshape(-1, 3)
    return {
        "speed": float(np.mean(np.abs(m[:, 0] - t[:, 0]) / np.abs(t[:, 0]))),
        "lane": float(np.mean(np.abs(m[:, 1] - t[:, 1]) / lane_width)),
        "aggressiveness": float(np.mean(np.abs(m[:, 2] - t[:, 2]) / np.abs(t[:, 2]))),
    }


class LiveTrace:
    """A trace file written as the steps are taken (a run that is stopped keeps what it did);
    `write_trace` replaces it at the end with the full rows (prediction errors, which need the
    future, and the summary)."""

    def __init__(self, path: str):
        self.f = open(path, "w")

    def __call__(self, o: StepOutput) -> None:
        b = o.belief
        self.f.write(json.dumps({"step": o.step, "t": o.t, "u": o.u.tolist(), "plan_status": o.plan_status,
                                 "belief_mean": None if b is None else b.mean.tolist(), "games": o.games,
                                 "failed": o.failed, "step_time_s": o.step_time_s, "update": o.update}) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def write_trace(ep: Episode, path: str) -> None:
    with open(path, "w") as f:
        for r in ep.rows:
            f.write(json.dumps(r) + "\n")
        f.write(json.dumps({"summary": ep.summary}) + "\n")
