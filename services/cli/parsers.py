"""The `lucidgames` command line's arguments: one sub-parser a command."""

from __future__ import annotations

import argparse

from lucidgames.services.dispatch.pool import WORKER_NICE
from lucidgames.services.scene.scenarios import SCENARIOS

from .commands import (_players_list, cmd_bench, cmd_belief, cmd_certs, cmd_coordinator, cmd_evaluate, cmd_fuzz,
                       cmd_replay, cmd_router, cmd_run, cmd_simulate, cmd_solve, cmd_traffic, cmd_worker)


def _world_arg(p: argparse.ArgumentParser) -> None:
    from lucidgames.services.sim.simulator import PAPER_WORLD, WORLDS

    p.add_argument("--world", choices=WORLDS, default=PAPER_WORLD,
                   help="how the simulated drivers act: the paper's (one joint game at everyone's true parameters) "
                        "or each its own game with noisy estimates of the others")


def _scenario_args(p: argparse.ArgumentParser, method: bool = False, scene: bool = True) -> None:
    from lucidgames.protocol.keys import DEFAULT_NAMESPACE, DEFAULT_SCENE

    from lucidgames.services.coordinator.core import METHODS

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
    w.add_argument("--nice", type=int, default=WORKER_NICE,
                   help="run this much below normal CPU priority, so that a coordinator on the same machine "
                        "plans first (default %(default)s; 0: normal priority)")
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
    r.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                   help="[s] a control by then each step (0: none); auto (the default): none in lock-step, "
                        "with --realtime 0.85 of the period between observations, as the coordinator's")
    _timing_args(r)
    _world_arg(r)
    add_connection_args(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("coordinator", help="run the coordinator service (estimator + planner)")
    _scenario_args(c, method=True)
    # a robot needs a control every period, whatever the pool does: a share of the period observed
    c.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                   help="[s] a control by then each step (0: none); auto (the default): 0.85 of the period "
                        "between observations, the median of the last five")
    _pipeline_arg(c, "auto: on, observations coming at their own pace")
    c.add_argument("--output-format", choices=("msgpack", "json"), default="msgpack",
                   help="how control, prediction, report, belief and error are put (each put says its encoding; "
                        "a get answers the latest in the format its ?format= asks)")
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

    from lucidgames.services.coordinator.core import METHODS
    from lucidgames.services.tools.faults import FAULTS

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
    b.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                   help="[s] bench step: a control by then each step (0: none); auto (the default): none in "
                        "lock-step, with --realtime 0.85 of the period between observations")
    b.add_argument("--fault", choices=FAULTS, default="none",
                   help="bench step: a fault from a third of each episode on, beside clean episodes")
    b.add_argument("--hang-worker", action="store_true", help="bench step: --fault hang-worker (one worker SIGSTOPped)")
    _timing_args(b)
    b.set_defaults(func=cmd_bench)


def _deadline(text: str):
    """--deadline: "auto" or a time [s] >= 0."""
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds or auto, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 or auto, got {text!r}")
    return v


def _pipeline_arg(p, auto: str) -> None:
    p.add_argument("--pipeline", choices=("auto", "on", "off"), default="auto",
                   help="solve each step's estimator games ahead, from the step before, and publish the "
                        f"control before the update ({auto})")


def _timing_args(p) -> None:
    p.add_argument("--realtime", action="store_true",
                   help="the simulated world observes every knot (0.15 s) of wall time, as a sensor does, "
                        "instead of waiting for each control")
    _pipeline_arg(p, "auto: on with --realtime, off in lock-step")
