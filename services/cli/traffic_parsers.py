"""The command line's parsers for recorded traffic: `replay`, `traffic` and `fit-mixture`."""

from __future__ import annotations

import argparse

from .traffic_commands import cmd_fit_mixture, cmd_replay, cmd_traffic


def _numbers(n: int):
    """n finite numbers, comma-separated."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            v = tuple(float(x) for x in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} numbers separated by commas, got {text!r}") from None
        if len(v) != n or not all(abs(x) < float("inf") for x in v):
            raise argparse.ArgumentTypeError(f"expected {n} finite numbers separated by commas, got {text!r}")
        return v
    parse.__name__ = f"{n} numbers"
    return parse


_pair, _triple = _numbers(2), _numbers(3)


def traffic_parsers(sub) -> None:
    """Recorded traffic: replayed, made with SUMO, and the mixture fitted on it."""
    from lucidgames.protocol.session import add_connection_args

    from .parsers import _METHOD_HELP, _count, _json_arg, _methods, _namespace_arg, _pipeline_arg, _positive

    r = sub.add_parser("replay", help="recorded traffic through the coordinator, scored beside constant velocity")
    r.add_argument("logs", nargs="+", metavar="LOG", help="a CSV log, or a folder of them (one scene each)")
    r.add_argument("--scene-file", required=True, metavar="FILE", help="the logs' road (see deploy/scenes/)")
    r.add_argument("--robot", default=None, metavar="ID", help="the robot's id (default: the scene's, else the first row's)")
    r.add_argument("--method", choices=_methods(), default="lucidgames", help=_METHOD_HELP)
    r.add_argument("--prediction", choices=("game", "mixture"), default=None,
                   help="the other vehicles' prediction (default: the scene file's estimator.prediction)")
    r.add_argument("--game-prediction", choices=("mean", "sigma-mean"), default=None,
                   help="the game's prediction: at the belief mean, or the sigma points' weighted mean "
                        "(default: the scene file's estimator.game_prediction)")
    r.add_argument("--workers", type=_count(0), default=2, help="local worker processes (0: use running workers)")
    _json_arg(r)
    r.add_argument("--out", default=None, metavar="DIR", help="report.md and figures")
    r.add_argument("--observe", choices=("full", "positions"), default="full",
                   help="what the replay's sensor gives of the other vehicles: the logged state, or positions alone")
    r.add_argument("--position-noise", type=float, default=0.0, metavar="M",
                   help="[m] Gaussian noise on each position with --observe positions (seeded)")
    r.add_argument("--drop", type=float, default=0.0, metavar="P",
                   help="the share of the other vehicles' rows missed at random (seeded), to test missed detections")
    _pipeline_arg(r, "auto: off (lock-step)")
    _namespace_arg(r, default="lucidreplay")
    add_connection_args(r, secure=False)
    r.set_defaults(func=cmd_replay)

    t = sub.add_parser("traffic", help="recorded traffic from SUMO (pip install -e '.[traffic]'), as replay logs")
    t.add_argument("kind", choices=("highway", "onramp", "offramp", "lanedrop"),
                   help="the road SUMO drives: straight, an acceleration lane from an on-ramp, a deceleration "
                        "lane to an off-ramp, or the rightmost lane ending")
    t.add_argument("--scenes", type=_count(1), default=20, help="logs to write")
    t.add_argument("--seed", type=int, default=1, help="SUMO's seed for the first scene")
    t.add_argument("--lanes", type=_count(1), default=3, help="through lanes")
    t.add_argument("--lane-width", type=_positive, default=3.5, help="[m]")
    t.add_argument("--car-following", choices=("mix", "IDM", "Krauss"), default="mix",
                   help="mix: IDM and Krauss cars and IDM trucks of varied kinds; else cars of one model")
    t.add_argument("--tau", type=_positive, default=None, help="[s] the drivers' reaction time (one model only)")
    t.add_argument("--sigma", type=float, default=None, help="Krauss' driver imperfection, 0 to 1")
    t.add_argument("--speed-factor", type=_pair, default=None, metavar="MEAN,STD",
                   help="desired speeds as a normal share of the limit (one model only; default 1.0,0.1)")
    t.add_argument("--lane-change", choices=("SL2015", "LC2013"), default="SL2015", help="SUMO's lane-change model")
    t.add_argument("--flow", type=float, default=2400.0, help="[veh/h] on the main road")
    t.add_argument("--noise", type=_triple, default=None, metavar="POS,HEADING,SPEED",
                   help="a sensor's Gaussian noise added to every row: [m], [rad], [m/s] standard deviations")
    t.add_argument("--out", required=True, metavar="DIR", help="the logs and their scene.toml")
    t.set_defaults(func=cmd_traffic)

    m = sub.add_parser("fit-mixture", help="choose the driver mixture's constants on calibration traffic, "
                                           "report them on held-out traffic")
    m.add_argument("calibration", nargs="+", metavar="DIR",
                   help="folders of logs with their scene.toml (as `lucidgames traffic` writes), chosen on")
    m.add_argument("--held-out", nargs="+", required=True, metavar="DIR", help="folders reported on, never chosen on")
    m.add_argument("--workers", type=_count(1), default=2, help="local worker processes")
    m.add_argument("--out", required=True, metavar="DIR", help="fit.json")
    _namespace_arg(m, default="lucidfit")
    add_connection_args(m, secure=False)
    m.set_defaults(func=cmd_fit_mixture)
