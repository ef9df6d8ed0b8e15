"""The `lucidgames` command line's arguments: one sub-parser a command."""

from __future__ import annotations

import argparse

from lucidgames.services.dispatch.pool import WORKER_NICE
from lucidgames.services.scene.scenarios import SCENARIOS

from .traffic_parsers import traffic_parsers
from .commands import (_players_list, cmd_bench, cmd_belief, cmd_calibrate, cmd_certs, cmd_coordinator, cmd_evaluate, cmd_fuzz,
                       cmd_router, cmd_run, cmd_simulate, cmd_solve, cmd_worker)


def _world_arg(p: argparse.ArgumentParser) -> None:
    from lucidgames.services.sim.simulator import PAPER_WORLD, WORLDS

    p.add_argument("--world", choices=WORLDS, default=PAPER_WORLD,
                   help="how the simulated drivers act: the paper's (one joint game at everyone's true parameters) "
                        "or each its own game with noisy estimates of the others")


def _metres(most: float):
    """A distance [m] from 0 to `most`."""
    return _checked(float, "metres", lambda v: 0.0 <= v <= most, f"0 to {most:g} m")


def _observe_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--observe", choices=("full", "positions"), default="full",
                   help="what the world observes of the other vehicles: their full state, or their positions "
                        "alone (heading and speed unmeasured, as from a perception stack)")
    p.add_argument("--position-noise", type=_metres(2.0), default=None, metavar="M",
                   help="[m] the standard deviation of each observed position with --observe positions "
                        "(default: the world's observation noise)")


_METHOD_HELP = ("how the robot plans: lucidgames (UKF estimate, plan at the belief mean), robust (with safety "
                "ellipses around the sigma points), oracle (true objectives), prior (no estimation), "
                "constant-velocity (the others on straight lines)")


def _namespace_arg(p: argparse.ArgumentParser, default: str | None = None, what: str = "") -> None:
    from lucidgames.protocol.keys import DEFAULT_NAMESPACE

    p.add_argument("--namespace", default=default or DEFAULT_NAMESPACE,
                   help="the first segment of every key expression" + what)


def _scenario_args(p: argparse.ArgumentParser, method: bool = False, scene: bool = True) -> None:
    from lucidgames.protocol.keys import DEFAULT_SCENE

    p.add_argument("--scenario", choices=SCENARIOS, default="merging", help="the paper's scenario to sample")
    p.add_argument("--players", type=int, default=3, choices=(2, 3, 4), help="vehicles, the robot included")
    p.add_argument("--seed", type=int, default=0, help="scenario sample: initial states and true objectives")
    if method:
        p.add_argument("--method", choices=_methods(), default="robust", help=_METHOD_HELP)
    _namespace_arg(p)
    if scene:
        p.add_argument("--scene", default=DEFAULT_SCENE, help="the scene's name in the key expressions")
        p.add_argument("--scene-file", default=None, metavar="FILE",
                       help="a user's road as a TOML scene file (see deploy/scenes/); replaces --scenario")


class _Help(argparse.HelpFormatter):
    """Each option's help line ends with its default, when it has one worth saying."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "%(default)" in text or default in (None, False, [], argparse.SUPPRESS) or not action.option_strings:
            return text
        if isinstance(default, list):
            default = ",".join(str(v) for v in default)
        return f"{text} (default: {default})"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lucidgames")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    """Every parser of the command line, its sub-parsers too, shows the defaults."""

    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", _Help)
        super().__init__(*args, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lucidgames", description="LUCIDGAMES (online unscented inverse dynamic games) over Zenoh: "
                "estimate the other drivers' objectives and plan the robot's trajectory")
    p.add_argument("--version", action="version", version=f"lucidgames {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _service_parsers(sub)
    _study_parsers(sub)
    traffic_parsers(sub)
    _bench_parser(sub)
    return p


def _positive(text: str) -> float:
    """A duration or time [s] > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a time > 0 s, got {text!r}")
    return v


def _checked(cast, what: str, ok, want: str):
    """A value `cast` from the text, refused unless ok(value): "expected {want}"."""
    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return v
    parse.__name__ = want
    return parse


def _count(least: int):
    """An integer >= `least`."""
    return _checked(int, "an integer", lambda v: v >= least, f"an integer >= {least}")


def _service_parsers(sub) -> None:
    from lucidgames.protocol.keys import DEFAULT_SCENE
    from lucidgames.protocol.session import add_connection_args

    w = sub.add_parser("worker", help="start K stateless GNEP worker processes")
    w.add_argument("--count", type=_count(0), default=0, help="worker processes (0: one per core)")
    _namespace_arg(w)
    w.add_argument("--nice", type=int, default=WORKER_NICE,
                   help="run this much below normal CPU priority, so that a coordinator on the same machine "
                        "plans first (0: normal priority)")
    w.add_argument("--identity", default=None, metavar="NAME",
                   help="with --secure: this pool's own certificate (worker-K of `certs --workers N`); its workers' ids "
                        "are then NAME, or NAME.0, NAME.1, ...")
    add_connection_args(w)
    w.set_defaults(func=cmd_worker)

    r = sub.add_parser("router", help="run a Zenoh router for pools that span machines")
    _namespace_arg(r, what="; with --secure, the one its rules cover")
    add_connection_args(r)
    r.set_defaults(func=cmd_router)

    r = sub.add_parser("run", help="run one closed-loop episode on the embedded default")
    _scenario_args(r, method=True)
    r.add_argument("--duration", type=_positive, default=8.0, help="episode length [s]")
    r.add_argument("--workers", type=_count(0), default=2, help="local worker processes (0: use running workers)")
    r.add_argument("--trace", default=None, metavar="FILE", help="write JSON lines, one per step")
    r.add_argument("--plot", default=None, metavar="FILE", help="write a PNG of the episode")
    r.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                   help="[s] a control by then each step (0: none); auto: none in lock-step, "
                        "with --realtime 0.85 of the period between observations, as the coordinator's")
    _timing_args(r)
    _world_arg(r)
    _observe_arg(r)
    add_connection_args(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("coordinator", help="run the coordinator service (estimator + planner)")
    _scenario_args(c, method=True)
    # a robot needs a control every period, whatever the pool does: a share of the period observed
    c.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                   help="[s] a control by then each step (0: none); auto: 0.85 of the period "
                        "between observations, the median of the last five")
    _pipeline_arg(c, "auto: on, observations coming at their own pace")
    c.add_argument("--output-format", choices=("msgpack", "json"), default="msgpack",
                   help="how control, prediction, report, belief and error are put (each put says its encoding; "
                        "a get answers the latest in the format its ?format= asks)")
    add_connection_args(c)
    c.set_defaults(func=cmd_coordinator)

    m = sub.add_parser("simulate", help="run the simulated world against a running coordinator")
    _scenario_args(m)
    m.add_argument("--duration", type=_positive, default=8.0, help="episode length [s]")
    m.add_argument("--control-timeout", type=_positive, default=60.0,
                   help="[s] wait this long for each control (a warning every 5 s names what is missing)")
    _world_arg(m)
    _observe_arg(m)
    add_connection_args(m)
    m.set_defaults(func=cmd_simulate)

    k = sub.add_parser("certs", help="a CA and a certificate per role (router, coordinator, worker, sensor, viewer) "
                                     "for --secure")
    k.add_argument("dir", metavar="DIR", help="the folder to write them to")
    k.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="an address clients dial the router at, besides localhost and 127.0.0.1 (repeatable)")
    k.add_argument("--days", type=_count(1), default=365, help="validity [days]")
    k.add_argument("--overwrite", action="store_true", help="replace an existing authority")
    k.add_argument("--workers", type=_count(0), default=0,
                   help="also a certificate per worker, worker-1 ... worker-N (`worker --identity`); the router then "
                        "admits only those for workers, each for its own ids")
    k.add_argument("--scene", action="append", default=[], metavar="SCENE",
                   help="also a coordinator certificate for SCENE alone, coordinator-SCENE, which the coordinator of "
                        "that scene takes (repeatable); the shared one then may not serve it")
    k.set_defaults(func=cmd_certs)

    q = sub.add_parser("belief", help="query the current belief and print it as JSON")
    _namespace_arg(q)
    q.add_argument("--scene", default=DEFAULT_SCENE, help="the scene's name in the key expressions")
    q.add_argument("--timeout", type=_positive, default=10.0, help="[s] wait this long for an answer")
    add_connection_args(q)
    q.set_defaults(func=cmd_belief)


def _study_parsers(sub) -> None:
    from lucidgames.protocol.session import add_connection_args

    s = sub.add_parser("solve", help="solve one sampled game from a cold start")
    _scenario_args(s, scene=False)
    _json_arg(s)
    s.set_defaults(func=cmd_solve)

    e = sub.add_parser("evaluate", help="Monte Carlo study of every method on the same samples")
    e.add_argument("--scenario", choices=SCENARIOS + ("all",), default="all", help="the scenarios to study")
    e.add_argument("--players", type=int, default=3, choices=(2, 3, 4), help="vehicles, the robot included")
    e.add_argument("--runs", type=_count(1), default=50, help="episodes per scenario and method")
    e.add_argument("--duration", type=_positive, default=12.0, help="episode length [s]")
    e.add_argument("--seed", type=int, default=0, help="the first run's scenario sample; run r uses seed + r")
    e.add_argument("--workers", type=_count(0), default=2, help="local worker processes (0: use running workers)")
    e.add_argument("--out", required=True, metavar="DIR", help="summary.json, runs.jsonl, figures and report.md")
    _estimator_arg(e)
    _world_arg(e)
    _observe_arg(e)
    add_connection_args(e, secure=False)
    e.set_defaults(func=cmd_evaluate)

    c = sub.add_parser("calibrate", help="choose estimator settings on calibration seeds, report them on held-out ones")
    c.add_argument("--candidate", action="append", type=_settings, default=None, metavar="SETTINGS",
                   help="estimator settings to try, as for --estimator (repeat; default: alpha 0.5, 0.3, 0.1)")
    c.add_argument("--baseline", type=_settings, default="", metavar="SETTINGS",
                   help="the settings the choice is compared with (empty: the current defaults)")
    c.add_argument("--scenario", choices=SCENARIOS + ("all",), default="all", help="the scenarios to calibrate on")
    c.add_argument("--players", type=int, default=3, choices=(2, 3, 4), help="vehicles, the robot included")
    c.add_argument("--seeds", type=_seed_range, default="1000-1007", metavar="A-B",
                   help="calibration seeds (not 0-49, the study's)")
    c.add_argument("--held-out", type=_seed_range, default="2000-2007", metavar="A-B",
                   help="seeds the choice is reported on, never chosen on ('none' for none)")
    c.add_argument("--duration", type=_positive, default=6.0, help="episode length [s]")
    c.add_argument("--workers", type=_count(0), default=2, help="local worker processes (0: use running workers)")
    c.add_argument("--out", required=True, metavar="DIR", help="calibration.json and calibration.md")
    _world_arg(c)
    _observe_arg(c)
    add_connection_args(c, secure=False)
    c.set_defaults(func=cmd_calibrate)

    f = sub.add_parser("fuzz", help="property-based fuzzing of the worker, observation and belief endpoints "
                                    "(pip install -e '.[fuzz]')")
    f.add_argument("endpoint", choices=("worker", "observation", "belief", "all", "limits"),
                   help="what to fuzz; limits: the requests past the worker's limits and a flood, timed")
    f.add_argument("--cases", type=_count(1), default=10_000, help="cases per endpoint")
    f.add_argument("--seed", type=int, default=0, help="hypothesis's seed")
    f.set_defaults(func=cmd_fuzz)


def _bench_parser(sub) -> None:
    from lucidgames.services.tools.faults import FAULTS

    b = sub.add_parser("bench", help="benchmarks: solve, dispatch, step")
    which = b.add_subparsers(dest="what", required=True, metavar="BENCHMARK")
    bs = which.add_parser("solve", help="cold and warm solves of sampled games, in this process")
    bs.add_argument("--players", type=_players_list, default=[2, 3, 4], help="player counts, comma-separated")
    bs.add_argument("--games", type=_count(1), default=20, help="sampled games per player count")
    bs.add_argument("--scenario", choices=SCENARIOS, default="merging", help="the scenario to sample")
    _json_arg(bs)
    bd = which.add_parser("dispatch", help="a batch of games through Zenoh to local worker processes")
    bd.add_argument("--workers", type=_count(1), default=2, help="local worker processes")
    bd.add_argument("--games", type=_count(1), default=20, help="games in the batch")
    bd.add_argument("--players", type=int, choices=(2, 3, 4), default=3, help="vehicles per game")
    bd.add_argument("--scenario", choices=SCENARIOS, default="merging", help="the scenario to sample")
    _json_arg(bd)
    bt = which.add_parser("step", help="closed-loop episodes over Zenoh, timed per step")
    # the paper's timing table ran its 12 s MPC episodes; the first steps, with the prior's
    # far-apart sigma points, cost most, so shorter episodes read slower
    bt.add_argument("--duration", type=_positive, default=12.0, help="[s] episode length")
    bt.add_argument("--seeds", type=_count(1), default=4, help="episodes per player count")
    bt.add_argument("--method", choices=_methods(), default="lucidgames", help=_METHOD_HELP)
    bt.add_argument("--workers", type=_count(0), default=2, help="local worker processes (0: use running workers)")
    bt.add_argument("--players", type=_players_list, default=[2, 3, 4], help="player counts, comma-separated")
    bt.add_argument("--scenario", choices=SCENARIOS, default="merging", help="the scenario to sample")
    _json_arg(bt)
    bt.add_argument("--deadline", type=_deadline, default="auto", metavar="SECONDS|auto",
                    help="[s] a control by then each step (0: none); auto: none in lock-step, with --realtime "
                         "0.85 of the period between observations")
    bt.add_argument("--fault", choices=FAULTS, default="none",
                    help="a fault from a third of each episode on, beside clean episodes")
    bt.add_argument("--hang-worker", action="store_true", help="the same as --fault hang-worker (one worker SIGSTOPped)")
    _observe_arg(bt)
    _timing_args(bt)
    b.set_defaults(func=cmd_bench)


def _settings(text: str):
    from lucidgames.services.estimation.settings import parse_settings

    try:
        return parse_settings(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _estimator_arg(p) -> None:
    from lucidgames.services.estimation.settings import SETTINGS

    known = "; ".join(f"{k}: {why}" for k, (_, why) in SETTINGS.items())
    p.add_argument("--estimator", type=_settings, default="", metavar="SETTINGS",
                   help=f"estimator settings over the defaults, 'name=value ...' ({known})")


def _seed_range(text: str) -> tuple[int, ...]:
    if text == "none":
        return ()
    a, dash, b = text.partition("-")
    try:
        lo, hi = int(a), int(b) if dash else int(a)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give seeds as A-B or A") from None
    if hi < lo or lo < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= A <= B")
    return tuple(range(lo, hi + 1))


def _methods() -> tuple[str, ...]:
    from lucidgames.services.coordinator.core import METHODS

    return METHODS


def _json_arg(p) -> None:
    p.add_argument("--json", action="store_true", help="print one line of JSON instead of a readable report")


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
