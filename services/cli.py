"""The `lucidgames` command line."""

from __future__ import annotations

import argparse
import json
import sys

from .scenarios import SCENARIOS


def _players_list(text: str) -> list[int]:
    try:
        vals = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or any(not 2 <= v <= 4 for v in vals):
        raise argparse.ArgumentTypeError("player counts must be between 2 and 4")
    return vals


def _print_human(d: dict):
    for k, v in d.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x) for x in v) + "]"
        print(f"{k:>20}: {v}")


def cmd_solve(a) -> int:
    from .solve_report import solve_scenario

    rep = solve_scenario(a.scenario, a.players, a.seed)
    if a.json:
        print(json.dumps(rep))
    else:
        _print_human(rep)
    return 0 if rep["status"] == "solved" else 1


def cmd_bench(a) -> int:
    from tqdm import tqdm

    if a.what == "solve":
        from .bench_solve import bench_solve

        with tqdm(total=len(a.players) * a.games, disable=a.json, desc="bench solve") as bar:
            out = bench_solve(a.players, a.games, a.scenario, progress=bar.update)
    elif a.what == "dispatch":
        from .bench_dispatch import bench_dispatch

        out = bench_dispatch(a.workers, a.games, a.players[0], a.scenario)
    elif a.what == "step":
        from .bench_step import bench_step

        fault = "hang-worker" if a.hang_worker else a.fault
        out = bench_step(a.players, a.workers, a.duration, a.seeds, a.method, deadline_s=a.deadline or None,
                         fault=fault, realtime=a.realtime, pipeline=_pipeline(a.pipeline))
    else:
        raise SystemExit(f"unknown benchmark {a.what!r}")
    from .machine import describe

    out["machine"] = describe()
    print(json.dumps(out) if a.json else json.dumps(out, indent=2))
    return 0


def _stop_on_signal():
    """An event that SIGINT or SIGTERM sets (instead of unwinding)."""
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _wait_for_signal(stop_check=None, stop=None):
    stop = stop or _stop_on_signal()
    while not stop.is_set():
        if stop_check is not None and stop_check():
            break
        stop.wait(0.2)


def cmd_worker(a) -> int:
    import os

    from lucidgames.protocol.keys import namespace

    from .pool import WorkerPool

    namespace(a.namespace)
    count = a.count or os.cpu_count() or 1
    if count < 1:
        raise SystemExit("--count must be >= 1")
    stop = _stop_on_signal()  # before the pool starts: a stop at any moment stops it
    if a.secure:
        from lucidgames.protocol.secure import check_cert_dir

        check_cert_dir(a.secure, "worker")  # here, not in each process
    pool = WorkerPool(count, a.namespace, a.connect, a.listen, a.config, quiet=False, secure=a.secure)
    try:
        stop.wait(1.0)
        dead = [(pid, p.returncode) for pid, p in zip(pool.pids, pool.procs) if p.poll() is not None]
        if dead and not stop.is_set():
            raise RuntimeError(f"{len(dead)} of {count} worker(s) exited at start (pid, exit code): {dead}")
        where = "" if not a.listen else f", listening on {pool.listen}"
        print(f"lucidgames: {count} worker(s) in namespace {a.namespace!r}, pids {pool.pids}{where}", flush=True)
        _wait_for_signal(lambda: pool.alive() == 0, stop)
    finally:
        pool.stop()
    return 0


def cmd_router(a) -> int:
    import zenoh

    from lucidgames.protocol.session import config_from_args

    cfg = config_from_args(a, host=True, mode="router", role="router")
    with zenoh.open(cfg):
        where = a.listen or (f"the endpoints {a.config} sets" if a.config else ["tcp/127.0.0.1:7447"])
        if a.secure:
            where = f"{where} (TLS, client certificates from {a.secure}, access control for namespace {a.namespace!r})"
        print(f"lucidgames: Zenoh router listening on {where}", flush=True)
        _wait_for_signal()
    return 0


def cmd_run(a) -> int:
    from tqdm import tqdm

    from lucidgames.protocol.keys import namespace

    from .episode import EpisodeConfig, LiveTrace, run_episode, write_trace

    namespace(a.namespace)
    cfg = EpisodeConfig(a.scenario, a.players, a.method, a.seed, a.duration, a.workers, a.namespace, a.scene,
                        tuple(a.listen), tuple(a.connect), a.config, world=a.world, scene_file=a.scene_file,
                        deadline_s=a.deadline or None, secure=a.secure, realtime=a.realtime,
                        pipeline=_pipeline(a.pipeline))
    live = LiveTrace(a.trace) if a.trace else None
    try:
        ep = run_episode(cfg, progress_factory=lambda n: tqdm(total=n, desc=f"{a.scenario} {a.method}", unit="step"),
                         on_step=live)
    finally:
        if live is not None:
            live.close()
    if a.trace:
        write_trace(ep, a.trace)
    if a.plot:
        from .plotting import plot_episode

        plot_episode(ep, a.plot)
    print(json.dumps({"summary": ep.summary}, indent=2))
    return 0


def cmd_coordinator(a) -> int:
    import threading

    import zenoh

    from lucidgames.protocol.session import config_from_args

    from .coordinator import CoordinatorCore
    from .coordinator_service import CoordinatorService
    from .dispatch import Dispatcher
    from .scenarios import make_scenario
    from .scene import load_scene
    from .tracking import TrackedCoordinator

    scene = load_scene(a.scene_file) if a.scene_file else None
    if scene is not None and a.method == "oracle":
        raise ValueError("method oracle needs the true parameters, which a scene file does not have")
    with zenoh.open(config_from_args(a, host=True, role="coordinator")) as session, \
            Dispatcher(session, a.namespace) as disp:
        if scene is not None:
            # vehicles known by id, the game around the robot, objectives and prior as observed
            core = TrackedCoordinator(scene, a.method, disp.solve, deadline_s=a.deadline or None,
                                      pipeline=_pipeline(a.pipeline, True))
        else:
            sc = make_scenario(a.scenario, a.players, a.seed)
            core = CoordinatorCore(sc.spec, sc.theta[0], a.method, disp.solve, theta_true=sc.theta,
                                   deadline_s=a.deadline or None, pipeline=_pipeline(a.pipeline, True))
        service = CoordinatorService(session, a.namespace, a.scene, core,
                                     on_step=lambda o: print(f"step {o.step} {1e3 * o.step_time_s:.1f} ms", flush=True))
        stop = threading.Event()
        th = threading.Thread(target=service.serve, args=(stop,), daemon=True)
        th.start()
        print(f"lucidgames: coordinator for scene {a.scene!r} in namespace {a.namespace!r} ({a.method})", flush=True)
        try:
            _wait_for_signal()
        finally:
            stop.set()
            th.join(5.0)
            service.close()
    return 0


def cmd_simulate(a) -> int:
    from tqdm import tqdm
    import zenoh

    from lucidgames.protocol.session import config_from_args

    from .episode import episode_scenario
    from .simulator import SimulatorService, World, WorldOptions

    sc, _ = episode_scenario(a.scenario, a.players, a.seed, a.scene_file)
    steps = int(round(a.duration / sc.spec.dt))
    with zenoh.open(config_from_args(a, role="sensor")) as session:
        sim = SimulatorService(session, a.namespace, a.scene, World(sc, a.seed, WorldOptions(world=a.world)), control_timeout_s=a.control_timeout)
        with tqdm(total=steps, desc="simulate", unit="step") as bar:
            sim.run(steps, progress=lambda: bar.update(1))
        sim.close()
    clear = [r["clearance"] for r in sim.truth]
    print(json.dumps({"steps": steps, "missed_controls": sim.missed_controls,
                      "collisions": int(sum(c < 0 for c in clear)), "min_clearance_m": float(min(clear)),
                      "agent_collisions": int(sum(r["agent_clearance"] < 0 for r in sim.truth))}))
    return 0


def cmd_belief(a) -> int:
    import zenoh

    from lucidgames.protocol import keys
    from lucidgames.protocol.codec import unpack
    from lucidgames.protocol.session import config_from_args

    with zenoh.open(config_from_args(a, role="viewer")) as session:
        deadline_replies = []
        import time

        end = time.monotonic() + a.timeout
        while time.monotonic() < end and not deadline_replies:
            deadline_replies = list(session.get(keys.belief(a.namespace, a.scene), timeout=min(2.0, a.timeout)))
            if not deadline_replies:
                time.sleep(0.2)
        for r in deadline_replies:
            if r.ok is not None:
                print(json.dumps(unpack(r.ok.payload.to_bytes())))
                return 0
            print(f"error: {r.err.payload.to_bytes().decode(errors='replace')}", file=sys.stderr)
            return 1
    print(f"error: no belief at {keys.belief(a.namespace, a.scene)} within {a.timeout} s", file=sys.stderr)
    return 1


def cmd_evaluate(a) -> int:
    from tqdm import tqdm

    from .evaluation import StudyConfig, run_study
    from .report import checks, oracle_timing

    scen = SCENARIOS if a.scenario == "all" else (a.scenario,)
    cfg = StudyConfig(scenarios=scen, players=a.players, runs=a.runs, duration_s=a.duration, seed=a.seed,
                      workers=a.workers, listen=tuple(a.listen) or ("tcp/127.0.0.1:7450",), connect=tuple(a.connect),
                      world=a.world)
    total = len(scen) * a.runs * len(cfg.methods)
    with tqdm(total=total, desc="evaluate", unit="episode") as bar:
        def tick(s, r, m):
            bar.set_postfix_str(f"{s} run {r} {m}")
            bar.update(1)
        summary = run_study(cfg, a.out, progress=tick)
    for what, target, got, ok in checks(summary):
        print(f"{'n/a ' if ok is None else ('pass' if ok else 'FAIL')}  {what}: {got} (target {target})")
    for name, o in oracle_timing(summary).items():
        print(f"      {name}: within 1.25x of the oracle from {o['time_to_oracle_s']} s; ratio at 1/2/3 s "
              f"{[None if v is None else round(v, 3) for v in o['ratio_at'].values()]}")
    print(f"wrote {a.out}/{a.world}/ (summary.json, runs.jsonl, figures) and {a.out}/report.md")
    return 0


def cmd_certs(a) -> int:
    from .certs import make_certificates

    written = make_certificates(a.dir, a.host, a.days, a.overwrite)
    print(json.dumps({"dir": a.dir, "files": written}, indent=2))
    print(f"keep {a.dir}/ca-key.pem off the machines: it signs new identities", file=sys.stderr)
    return 0


def cmd_fuzz(a) -> int:
    import dataclasses

    try:
        import hypothesis  # noqa: F401
    except ImportError:
        raise RuntimeError("fuzz needs hypothesis: pip install -e '.[fuzz]'") from None
    from .fuzz import ENDPOINTS, FuzzBench, fuzz, probe_limits

    if a.endpoint == "limits":
        bench = FuzzBench()
        try:
            print(json.dumps(probe_limits(bench), indent=2))
        finally:
            bench.close()
        return 0
    results = fuzz(list(ENDPOINTS) if a.endpoint == "all" else [a.endpoint], a.cases, a.seed)
    print(json.dumps({"cases_per_endpoint": a.cases, "seed": a.seed,
                      "results": [dict(dataclasses.asdict(r), passed=r.passed) for r in results]}, indent=2))
    return 0 if all(r.passed for r in results) else 1


def cmd_traffic(a) -> int:
    from .sumo_traffic import make_traffic

    paths = make_traffic(a.kind, a.scenes, a.out, a.seed, lanes=a.lanes, lane_width=a.lane_width)
    print(json.dumps({"logs": len(paths), "out": a.out, "scene_file": f"{a.out}/scene.toml"}))
    return 0 if paths else 1


def cmd_replay(a) -> int:
    from tqdm import tqdm

    from .replay import ReplayConfig, run_replay, write_replay_report

    cfg = ReplayConfig(tuple(a.logs), a.scene_file, a.robot, a.method, a.workers, a.namespace,
                       listen=tuple(a.listen) or ("tcp/127.0.0.1:7451",), connect=tuple(a.connect), config_file=a.config,
                       prediction=a.prediction, game_prediction=a.game_prediction,
                       pipeline=_pipeline(a.pipeline, False))
    with tqdm(desc="replay", unit="log", disable=a.json) as bar:
        summary, scores = run_replay(cfg, progress=lambda name: (bar.set_postfix_str(name), bar.update(1)))
    if a.out:
        write_replay_report(summary, scores, a.out)
    if a.json:
        print(json.dumps(summary))
    else:
        out = {k: v for k, v in summary.items() if k != "ade_by_time"}
        print(json.dumps(out, indent=2))
    return 0


def _world_arg(p: argparse.ArgumentParser) -> None:
    from .simulator import PAPER_WORLD, WORLDS

    p.add_argument("--world", choices=WORLDS, default=PAPER_WORLD,
                   help="how the simulated drivers act: the paper's (one joint game at everyone's true parameters) "
                        "or each its own game with noisy estimates of the others")


def _scenario_args(p: argparse.ArgumentParser, method: bool = False, scene: bool = True) -> None:
    from lucidgames.protocol.keys import DEFAULT_NAMESPACE, DEFAULT_SCENE

    from .coordinator import METHODS

    p.add_argument("--scenario", choices=SCENARIOS, default="merging")
    p.add_argument("--players", type=int, default=3, choices=(2, 3, 4))
    p.add_argument("--seed", type=int, default=0, help="scenario sample: initial states and true objectives")
    if method:
        p.add_argument("--method", choices=METHODS, default="robust")
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    if scene:
        p.add_argument("--scene", default=DEFAULT_SCENE, help="the scene's name in the key expressions")
        p.add_argument("--scene-file", default=None, metavar="FILE",
                       help="a user's road as a TOML scene file (see deploy/scenes/); replaces --scenario")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lucidgames", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    _service_parsers(sub)
    _study_parsers(sub)
    return p


def _service_parsers(sub) -> None:
    from lucidgames.protocol.keys import DEFAULT_NAMESPACE, DEFAULT_SCENE
    from lucidgames.protocol.session import add_connection_args

    w = sub.add_parser("worker", help="start K stateless GNEP worker processes")
    w.add_argument("--count", type=int, default=0, help="worker processes (default: one per core)")
    w.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    add_connection_args(w)
    w.set_defaults(func=cmd_worker)

    r = sub.add_parser("router", help="run a Zenoh router for pools that span machines")
    r.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="with --secure: the namespace its rules cover")
    add_connection_args(r)
    r.set_defaults(func=cmd_router)

    r = sub.add_parser("run", help="run one closed-loop episode on the embedded default")
    _scenario_args(r, method=True)
    r.add_argument("--duration", type=float, default=8.0, help="episode length [s]")
    r.add_argument("--workers", type=int, default=2, help="local worker processes (0: use running workers)")
    r.add_argument("--trace", default=None, metavar="FILE", help="write JSON lines, one per step")
    r.add_argument("--plot", default=None, metavar="FILE", help="write a PNG of the episode")
    r.add_argument("--deadline", type=float, default=0.0,
                   help="[s] a control by then each step (default 0: none, the simulator waits in lock-step)")
    _timing_args(r)
    _world_arg(r)
    add_connection_args(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("coordinator", help="run the coordinator service (estimator + planner)")
    _scenario_args(c, method=True)
    # a robot needs a control every period, whatever the pool does: the 0.15 s knots less a margin
    c.add_argument("--deadline", type=float, default=0.13, help="[s] a control by then each step (0: none)")
    _pipeline_arg(c, "auto: on, observations coming at their own pace")
    add_connection_args(c)
    c.set_defaults(func=cmd_coordinator)

    m = sub.add_parser("simulate", help="run the simulated world against a running coordinator")
    _scenario_args(m)
    m.add_argument("--duration", type=float, default=8.0)
    m.add_argument("--control-timeout", type=float, default=60.0, help="[s] wait for the robot's control")
    _world_arg(m)
    add_connection_args(m)
    m.set_defaults(func=cmd_simulate)

    k = sub.add_parser("certs", help="a CA and a certificate per role (router, coordinator, worker, sensor, viewer) "
                                     "for --secure")
    k.add_argument("dir", metavar="DIR")
    k.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="an address clients dial the router at, besides localhost and 127.0.0.1 (repeatable)")
    k.add_argument("--days", type=int, default=365, help="validity")
    k.add_argument("--overwrite", action="store_true", help="replace an existing authority")
    k.set_defaults(func=cmd_certs)

    q = sub.add_parser("belief", help="query the current belief and print it as JSON")
    q.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    q.add_argument("--scene", default=DEFAULT_SCENE)
    q.add_argument("--timeout", type=float, default=10.0)
    add_connection_args(q)
    q.set_defaults(func=cmd_belief)


def _study_parsers(sub) -> None:
    from lucidgames.protocol.session import add_connection_args

    from .coordinator import METHODS
    from .faults import FAULTS

    s = sub.add_parser("solve", help="solve one sampled game from a cold start")
    _scenario_args(s, scene=False)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_solve)

    e = sub.add_parser("evaluate", help="Monte Carlo study of every method on the same samples")
    e.add_argument("--scenario", choices=SCENARIOS + ("all",), default="all")
    e.add_argument("--players", type=int, default=3, choices=(2, 3, 4))
    e.add_argument("--runs", type=int, default=50)
    e.add_argument("--duration", type=float, default=12.0)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--out", required=True, metavar="DIR")
    _world_arg(e)
    add_connection_args(e, secure=False)
    e.set_defaults(func=cmd_evaluate)

    r = sub.add_parser("replay", help="recorded traffic through the coordinator, scored beside constant velocity")
    r.add_argument("logs", nargs="+", metavar="LOG", help="a CSV log, or a folder of them (one scene each)")
    r.add_argument("--scene-file", required=True, metavar="FILE", help="the logs' road (see deploy/scenes/)")
    r.add_argument("--robot", default=None, metavar="ID", help="the robot's id (default: the scene's, else the first row's)")
    r.add_argument("--method", choices=METHODS, default="lucidgames")
    r.add_argument("--prediction", choices=("game", "mixture"), default=None,
                   help="the other vehicles' prediction (default: the scene file's estimator.prediction)")
    r.add_argument("--game-prediction", choices=("mean", "sigma-mean"), default=None,
                   help="the game's prediction: at the belief mean, or the sigma points' weighted mean "
                        "(default: the scene file's estimator.game_prediction)")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--json", action="store_true")
    r.add_argument("--out", default=None, metavar="DIR", help="report.md and figures")
    _pipeline_arg(r, "auto: off (lock-step)")
    r.add_argument("--namespace", default="lucidreplay")
    add_connection_args(r, secure=False)
    r.set_defaults(func=cmd_replay)

    t = sub.add_parser("traffic", help="recorded traffic from SUMO (pip install -e '.[traffic]'), as replay logs")
    t.add_argument("kind", choices=("highway", "onramp"))
    t.add_argument("--scenes", type=int, default=20)
    t.add_argument("--seed", type=int, default=1)
    t.add_argument("--lanes", type=int, default=3, help="through lanes")
    t.add_argument("--lane-width", type=float, default=3.5, help="[m]")
    t.add_argument("--out", required=True, metavar="DIR")
    t.set_defaults(func=cmd_traffic)

    f = sub.add_parser("fuzz", help="property-based fuzzing of the worker, observation and belief endpoints "
                                    "(pip install -e '.[fuzz]')")
    f.add_argument("endpoint", choices=("worker", "observation", "belief", "all", "limits"),
                   help="limits: the requests past the worker's limits and a flood, timed")
    f.add_argument("--cases", type=int, default=10_000, help="cases per endpoint")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=cmd_fuzz)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("what", choices=("solve", "dispatch", "step"))
    # the paper's timing table ran its 12 s MPC episodes; the first steps, with the prior's
    # far-apart sigma points, cost most, so shorter episodes read slower
    b.add_argument("--duration", type=float, default=12.0, help="[s] episode length for bench step")
    b.add_argument("--seeds", type=int, default=4, help="episodes per player count for bench step")
    b.add_argument("--method", choices=METHODS, default="lucidgames")
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--players", type=_players_list, default=[2, 3, 4])
    b.add_argument("--games", type=int, default=20)
    b.add_argument("--scenario", choices=SCENARIOS, default="merging")
    b.add_argument("--json", action="store_true")
    b.add_argument("--deadline", type=float, default=0.0, help="[s] bench step: a control by then each step (0: none)")
    b.add_argument("--fault", choices=FAULTS, default="none",
                   help="bench step: a fault from a third of each episode on, beside clean episodes")
    b.add_argument("--hang-worker", action="store_true", help="bench step: --fault hang-worker (one worker SIGSTOPped)")
    _timing_args(b)
    b.set_defaults(func=cmd_bench)


def _pipeline(choice: str, auto: bool | None = None) -> bool | None:
    """--pipeline: on, off, or auto (None: an episode's own choice, on with --realtime only: in
    lock-step the next observation never waits for a batch solved ahead)."""
    return auto if choice == "auto" else choice == "on"


def _pipeline_arg(p, auto: str) -> None:
    p.add_argument("--pipeline", choices=("auto", "on", "off"), default="auto",
                   help="solve each step's estimator games ahead, from the step before, and publish the "
                        f"control before the update ({auto})")


def _timing_args(p) -> None:
    p.add_argument("--realtime", action="store_true",
                   help="the simulated world observes every knot (0.15 s) of wall time, as a sensor does, "
                        "instead of waiting for each control")
    _pipeline_arg(p, "auto: on with --realtime, off in lock-step")


def _terminate(signum, frame):
    # a supervisor's SIGTERM unwinds like Ctrl-C: what the command started is stopped
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    import signal

    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # the reader of our output went away (`| head`): nothing to say to it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the flush at exit cannot fail again
        return 0
    except (ValueError, RuntimeError) as exc:  # caller mistakes and unmet preconditions
        print(f"lucidgames {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
