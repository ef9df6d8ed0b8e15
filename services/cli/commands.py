"""What each `lucidgames` command does, given its parsed arguments."""

from __future__ import annotations

import argparse
import json
import sys

from lucidgames.services.scene.scenarios import SCENARIOS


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
    from lucidgames.services.tools.solve_report import solve_scenario

    rep = solve_scenario(a.scenario, a.players, a.seed)
    if a.json:
        print(json.dumps(rep))
    else:
        _print_human(rep)
    return 0 if rep["status"] == "solved" else 1


def cmd_bench(a) -> int:
    from tqdm import tqdm

    if a.what == "solve":
        from lucidgames.services.tools.bench_solve import bench_solve

        with tqdm(total=len(a.players) * a.games, disable=a.json, desc="bench solve") as bar:
            out = bench_solve(a.players, a.games, a.scenario, progress=bar.update)
    elif a.what == "dispatch":
        from lucidgames.services.tools.bench_dispatch import bench_dispatch

        out = bench_dispatch(a.workers, a.games, a.players, a.scenario)
    elif a.what == "step":
        from lucidgames.services.tools.bench_step import bench_step

        fault = "hang-worker" if a.hang_worker else a.fault
        out = bench_step(a.players, a.workers, a.duration, a.seeds, a.method, a.scenario, **_episode_deadline(a.deadline),
                         fault=fault, realtime=a.realtime, pipeline=_pipeline(a.pipeline), observe=a.observe,
                         position_noise_m=a.position_noise)
    else:
        raise SystemExit(f"unknown benchmark {a.what!r}")
    from lucidgames.services.tools.machine import describe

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

    from lucidgames.services.dispatch.pool import WorkerPool

    namespace(a.namespace)
    count = a.count or os.cpu_count() or 1
    if count < 1:
        raise SystemExit("--count must be >= 1")
    stop = _stop_on_signal()  # before the pool starts: a stop at any moment stops it
    identity = None
    if a.identity and not a.secure:
        raise SystemExit("--identity names a certificate: it needs --secure")
    if a.secure:
        from lucidgames.protocol.secure import check_cert_dir, pick_identity

        from lucidgames.protocol.session import open_for

        identity = pick_identity(a.secure, "worker", identity=a.identity)
        check_cert_dir(a.secure, identity)  # here, not in each process
        with open_for(a, role=identity):  # the router covers this namespace, or say so now
            pass
        identity = None if identity == "worker" else identity
    if a.nice < 0:
        raise SystemExit("--nice must be >= 0: a worker may only lower its priority")
    pool = WorkerPool(count, a.namespace, a.connect, a.listen, a.config, quiet=False, secure=a.secure, nice=a.nice,
                      identity=identity)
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
    from lucidgames.protocol.secure import serve_router_info
    from lucidgames.protocol.session import config_from_args, open_session

    cfg = config_from_args(a, host=True, mode="router", role="router")
    with open_session(cfg) as session:
        # secured, it says which namespace it covers: a client of another is told, not denied silently
        info = serve_router_info(session, a.namespace) if a.secure else None
        where = a.listen or (f"the endpoints {a.config} sets" if a.config else ["tcp/127.0.0.1:7447"])
        if a.secure:
            where = f"{where} (TLS, client certificates from {a.secure}, access control for namespace {a.namespace!r})"
        print(f"lucidgames: Zenoh router listening on {where}", flush=True)
        _wait_for_signal()
        if info is not None:
            info.undeclare()
    return 0


def cmd_run(a) -> int:
    from tqdm import tqdm

    from lucidgames.protocol.keys import namespace

    from lucidgames.services.sim.episode import EpisodeConfig, LiveTrace, run_episode, write_trace

    namespace(a.namespace)
    cfg = EpisodeConfig(scenario=a.scenario, players=a.players, method=a.method, seed=a.seed, duration_s=a.duration,
                        workers=a.workers, namespace=a.namespace, scene=a.scene, listen=tuple(a.listen),
                        connect=tuple(a.connect), config_file=a.config, world=a.world, scene_file=a.scene_file,
                        **_episode_deadline(a.deadline), secure=a.secure, realtime=a.realtime,
                        pipeline=_pipeline(a.pipeline), observe=a.observe, position_noise_m=a.position_noise)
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
        from lucidgames.services.tools.plotting import plot_episode

        plot_episode(ep, a.plot)
    print(json.dumps({"summary": ep.summary}, indent=2))
    return 0


def _episode_deadline(deadline) -> dict:
    """An episode's deadline options from --deadline (seconds, 0 for none, or auto)."""
    if deadline == "auto":
        return {"deadline_s": None}
    return {"deadline_s": deadline or None, "follow_sensor": False}


def _deadline_options(deadline) -> dict:
    """A coordinator's deadline options from --deadline (seconds, 0 for none, or auto)."""
    # the robot applies each control one latency after its observation: plans start there
    if deadline == "auto":
        from lucidgames.services.coordinator.state import DEADLINE_SHARE

        return {"deadline_s": None, "deadline_share": DEADLINE_SHARE, "lead": True}
    return {"deadline_s": deadline or None, "lead": True}


def cmd_coordinator(a) -> int:

    from lucidgames.protocol.session import open_for

    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.coordinator.service import serving
    from lucidgames.services.dispatch.dispatcher import Dispatcher
    from lucidgames.services.scene.scenarios import make_scenario
    from lucidgames.services.scene.scene_file import load_scene
    from lucidgames.services.coordinator.tracking import TrackedCoordinator

    scene = load_scene(a.scene_file) if a.scene_file else None
    if scene is not None and a.method == "oracle":
        raise ValueError("method oracle needs the true parameters, which a scene file does not have")
    role = "coordinator"
    if a.secure:
        from lucidgames.protocol.secure import pick_identity

        role = pick_identity(a.secure, "coordinator", scene=a.scene)  # the scene's own certificate, if made
    with open_for(a, host=True, role=role) as session, \
            Dispatcher(session, a.namespace, requester=a.scene) as disp:
        if scene is not None:
            # vehicles known by id, the game around the robot, objectives and prior as observed
            core = TrackedCoordinator(scene, a.method, disp.solve, **_deadline_options(a.deadline),
                                      pipeline=_pipeline(a.pipeline, True))
        else:
            sc = make_scenario(a.scenario, a.players, a.seed)
            core = CoordinatorCore(sc.spec, sc.theta[0], a.method, disp.solve, theta_true=sc.theta,
                                   pipeline=_pipeline(a.pipeline, True), **_deadline_options(a.deadline))
        with serving(session, a.namespace, a.scene, core, output_format=a.output_format,
                     on_step=lambda o: print(f"step {o.step} {1e3 * o.step_time_s:.1f} ms", flush=True)):
            print(f"lucidgames: coordinator for scene {a.scene!r} in namespace {a.namespace!r} ({a.method})",
                  flush=True)
            _wait_for_signal()
    return 0


def cmd_simulate(a) -> int:
    from tqdm import tqdm

    from lucidgames.protocol.session import open_for

    from lucidgames.services.sim.episode import episode_scenario
    from lucidgames.services.sim.simulator import SimulatorService, World, WorldOptions

    sc, _ = episode_scenario(a.scenario, a.players, a.seed, a.scene_file)
    steps = int(round(a.duration / sc.spec.dt))
    with open_for(a, role="sensor") as session:
        where = ", ".join(a.connect) or ("the endpoints of " + a.config if a.config else "tcp/127.0.0.1:7447")
        sim = SimulatorService(session, a.namespace, a.scene, World(sc, a.seed, WorldOptions(world=a.world, observe=a.observe,
                                                                                 position_noise_m=a.position_noise)),
                               control_timeout_s=a.control_timeout, where=where,
                               warn=lambda m: print(f"lucidgames simulate: {m}", file=sys.stderr, flush=True))
        with tqdm(total=steps, desc="simulate", unit="step") as bar:
            sim.run(steps, progress=lambda: bar.update(1))
        sim.close()
    clear = [r["clearance"] for r in sim.truth]
    print(json.dumps({"steps": steps, "missed_controls": sim.missed_controls,
                      "collisions": int(sum(c < 0 for c in clear)), "min_clearance_m": float(min(clear)),
                      "agent_collisions": int(sum(r["agent_clearance"] < 0 for r in sim.truth))}))
    return 0


def cmd_belief(a) -> int:
    import time

    from lucidgames.protocol import keys
    from lucidgames.protocol.codec import unpack
    from lucidgames.protocol.session import open_for

    from lucidgames.services.coordinator.service import scene_has_coordinator

    key, token = keys.belief(a.namespace, a.scene), keys.coordinator_token(a.namespace, a.scene)
    with open_for(a, role="viewer") as session:
        end, told = time.monotonic() + a.timeout, False
        while True:
            for r in session.get(key, timeout=max(0.1, min(2.0, end - time.monotonic()))):
                if r.ok is not None:
                    print(json.dumps(unpack(r.ok.payload.to_bytes())))
                    return 0
                print(f"error: {r.err.payload.to_bytes().decode(errors='replace')}", file=sys.stderr)
                return 1
            if time.monotonic() >= end:
                break
            if not told and not scene_has_coordinator(session, a.namespace, a.scene, 0.5):
                told = True
                print(f"lucidgames belief: no coordinator serves scene {a.scene!r} in namespace {a.namespace!r} "
                      f"(no token at {token}); waiting up to {a.timeout:g} s (--timeout)", file=sys.stderr, flush=True)
            time.sleep(0.2)
        held = scene_has_coordinator(session, a.namespace, a.scene, 0.5)
    why = "a coordinator holds the scene but did not answer" if held else \
        f"no coordinator serves scene {a.scene!r} in namespace {a.namespace!r}: start one (`lucidgames coordinator` " \
        f"or `lucidgames run`), or name its --namespace and --scene"
    print(f"error: no belief at {key} within {a.timeout:g} s; {why}", file=sys.stderr)
    return 1


def cmd_evaluate(a) -> int:
    from tqdm import tqdm

    from lucidgames.services.tools.evaluation import StudyConfig, run_study
    from lucidgames.services.tools.report import checks, oracle_timing

    scen = SCENARIOS if a.scenario == "all" else (a.scenario,)
    cfg = StudyConfig(scenarios=scen, players=a.players, runs=a.runs, duration_s=a.duration, seed=a.seed,
                      workers=a.workers, listen=tuple(a.listen) or ("tcp/127.0.0.1:7450",), connect=tuple(a.connect),
                      world=a.world, estimator=a.estimator, observe=a.observe, position_noise_m=a.position_noise)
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


def cmd_calibrate(a) -> int:
    from tqdm import tqdm

    from lucidgames.services.estimation.settings import parse_settings
    from lucidgames.services.tools.calibration import CalibrationConfig, run_calibration, write_calibration

    scen = SCENARIOS if a.scenario == "all" else (a.scenario,)
    tried = a.candidate or [parse_settings(f"alpha={v}") for v in ("0.5", "0.3", "0.1")]
    cfg = CalibrationConfig(candidates=(a.baseline, *tried), seeds=a.seeds, held_out=a.held_out, scenarios=scen,
                            players=a.players, duration_s=a.duration, world=a.world, observe=a.observe,
                            position_noise_m=a.position_noise, workers=a.workers,
                            listen=tuple(a.listen) or ("tcp/127.0.0.1:7451",), connect=tuple(a.connect))
    total = len(scen) * (len(cfg.seeds) * (1 + len(cfg.candidates)) + len(cfg.held_out) * 3)
    with tqdm(total=total, desc="calibrate", unit="episode") as bar:
        def tick(s, seed, what):
            bar.set_postfix_str(f"{s} seed {seed} {what}")
            bar.update(1)
        result = run_calibration(cfg, progress=tick)
    path = write_calibration(result, a.out)
    for row in result["calibration"]:
        print(f"{row['objective']:8.3f}  {row['settings']}")
    print(f"chosen: {result['chosen']}; wrote {path}")
    return 0


def cmd_certs(a) -> int:
    from lucidgames.services.tools.certs import make_certificates

    written = make_certificates(a.dir, a.host, a.days, a.overwrite, a.workers, a.scene)
    print(json.dumps({"dir": a.dir, "files": written}, indent=2))
    print(f"keep {a.dir}/ca-key.pem off the machines: it signs new identities", file=sys.stderr)
    return 0


def cmd_fuzz(a) -> int:
    import dataclasses

    try:
        import hypothesis  # noqa: F401
    except ImportError:
        raise RuntimeError("fuzz needs hypothesis: pip install -e '.[fuzz]'") from None
    from lucidgames.services.tools.fuzz import ENDPOINTS, FuzzBench, fuzz
    from lucidgames.services.tools.fuzz_limits import probe_limits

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


def _pipeline(choice: str, auto: bool | None = None) -> bool | None:
    """--pipeline: on, off, or auto (None: an episode's own choice, on with --realtime only: in
    lock-step the next observation never waits for a batch solved ahead)."""
    return auto if choice == "auto" else choice == "on"
