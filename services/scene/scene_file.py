"""Scene files: a user's road, robot and estimator, in TOML.

Coordinates: x [m] runs along the driving direction; y = 0 is the right edge of the rightmost
through lane and y grows to the left. Lane i (0 the rightmost) has its centre at
(i + 0.5) lane_width; an acceleration lane, when there is one, is lane -1, below y = 0. Every
key is checked: an unknown one is an error that names it. See `deploy/scenes/` for examples.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, replace

import numpy as np

from lucidgames.protocol.game import Bounds, CostWeights, GameSpec, Road, Step

from lucidgames.services.estimation.estimator import PAPER_FILTER, Belief, EstimatorOptions
from lucidgames.services.estimation.settings import apply_settings

OPENING_M = 10.0  # [m] over which an acceleration lane with an x_start opens to its full width


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class RobotObjective:
    """The robot's own objective; None: taken from its first observation (its speed, its lane)."""

    id: str | None = None
    desired_speed: float | None = None  # [m/s]
    lane: int | None = None  # lane index (-1: the acceleration lane)
    aggressiveness: float = 1.0  # [-]


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """A road and what the coordinator needs to play games on it."""

    name: str
    road: Road
    lanes: int
    lane_width: float  # [m]
    speed_limit: float | None  # [m/s]
    radius: float  # [m] of every vehicle
    robot: RobotObjective = field(default_factory=RobotObjective)
    players: int = 3  # the robot and the vehicles nearest to it
    n_knots: int = 21
    dt: float = 0.15  # [s]
    prior: str = "observed"  # "observed": each vehicle's first observation; "fixed": prior_speed
    estimator: EstimatorOptions = field(default_factory=lambda: SCENE_FILTER)
    # knots over which a start inside another car or past the road's edge must be undone
    # (GameSpec.recovery_knots): recorded traffic does not always keep to the modelled road, and
    # a start that does asks for no allowance
    recovery_knots: int = 10
    # the other vehicles' published prediction: "mixture" (services.estimation.hypotheses: the game's,
    # constant velocity's and a fading acceleration's, weighted by how well each has predicted
    # the vehicle), or "game" (the game's at the belief, the paper's); measured on recorded traffic
    prediction: str = "mixture"
    # the proximity penalty's lateral scale (CostWeights.lateral_scale; 1: the paper's): 2 keeps
    # a car alongside in the next lane out of the interaction zone and the robot a margin from it
    lateral_scale: float = 2.0
    # the game's prediction of the others: "mean" (at the belief mean, the paper's) or
    # "sigma-mean" (tracking.sigma_mean_prediction)
    game_prediction: str = "mean"

    def spec(self, players: int | None = None) -> GameSpec:
        M = self.players if players is None else players
        top = self.speed_limit * 1.5 if self.speed_limit else Bounds().speed_max
        return GameSpec(radii=(self.radius,) * M, road=self.road, n_knots=self.n_knots, dt=self.dt,
                        bounds=Bounds(speed_max=max(Bounds().speed_max, top)), recovery_knots=self.recovery_knots,
                        weights=CostWeights(lateral_scale=self.lateral_scale))

    def lane_centre(self, lane: int) -> float:
        """The centre [m] of lane `lane` (-1: the acceleration lane)."""
        return (lane + 0.5) * self.lane_width

    def lane_of(self, y: float) -> int:
        """The index of the lane that y [m] lies in, clipped to the road's lanes."""
        low = -1 if self.road.y_base < 0 or any(s.height < 0 for s in self.road.steps) else 0
        return int(np.clip(np.floor(y / self.lane_width), low, self.lanes - 1))

    def robot_theta(self, x_robot: np.ndarray) -> np.ndarray:
        """(3,) the robot's objective, what the scene leaves open taken from its state x (4,)."""
        r = self.robot
        speed = float(x_robot[3]) if r.desired_speed is None else r.desired_speed
        lane = self.lane_of(float(x_robot[1])) if r.lane is None else r.lane
        return np.array([speed, self.lane_centre(lane), r.aggressiveness])

    def initial(self, x: np.ndarray, space) -> tuple[np.ndarray, Belief]:
        """The robot's objective and the prior belief from the first observation x (M, 4):
        with prior "observed" each vehicle is first believed to want its observed speed in its
        current lane, with the prior's spread; the belief is in `space`'s layout."""
        robot = self.robot_theta(x[0])
        prior = space.prior()
        if self.prior == "observed":
            mean = prior.mean.reshape(-1, 3).copy()
            for k, a in enumerate(space.agents):
                mean[k, 0] = max(0.0, float(x[a, 3]))
                mean[k, 1] = self.lane_centre(self.lane_of(float(x[a, 1])))
            prior = Belief(space.project(mean.ravel()), prior.cov)
        return robot, prior


# --- reading a file
_TOP = {"road", "vehicles", "robot", "game", "estimator"}
_ROAD = {"lanes", "lane_width", "speed_limit", "acceleration_lane", "closures"}
_ACCEL = {"x_start", "x_end", "taper"}
_CLOSURE = {"lane", "x_start", "x_end", "taper"}
_ROBOT = {"id", "desired_speed", "lane", "aggressiveness"}
_GAME = {"players", "knots", "dt", "recovery_knots", "lateral_scale"}
_ESTIMATOR = {"prior", "prior_speed", "prior_std", "prior_aggressiveness", "measurement_std", "process_std",
              "prediction", "game_prediction", "alpha", "alphas", "beta", "kappa", "gate", "box",
              "forgetting", "sigma_iterations", "relinearize"}
PREDICTIONS = ("game", "mixture")
# a scene file's filter, unless it sets one: the paper's (alpha 1, points projected, no
# relinearisation). The built-in scenarios' calibrated one predicted recorded traffic no better
# and made its slowest steps three times longer (docs/results/replay.md).
SCENE_FILTER = PAPER_FILTER
GAME_PREDICTIONS = ("mean", "sigma-mean")


def load_scene(path: str) -> SceneConfig:
    """Read and check a scene file."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise SceneError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not TOML: {exc}") from None
    name = os.path.splitext(os.path.basename(path))[0]
    try:
        return parse_scene(data, name)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None


def parse_scene(data: dict, name: str = "scene") -> SceneConfig:
    _keys(data, _TOP, "")
    road_t = _table(data, "road", required=True)
    _keys(road_t, _ROAD, "road.")
    lanes = _int(road_t, "road.lanes", 1, 8, required=True)
    width = _num(road_t, "road.lane_width", 2.0, 6.0, default=3.6)
    limit = _num(road_t, "road.speed_limit", 1.0, 80.0, default=None)
    road = _road(road_t, lanes, width)
    veh = _table(data, "vehicles")
    _keys(veh, {"radius"}, "vehicles.")
    radius = _num(veh, "vehicles.radius", 0.3, 3.0, default=1.1)
    rob = _table(data, "robot")
    _keys(rob, _ROBOT, "robot.")
    rid = rob.get("id")
    if rid is not None and not isinstance(rid, str):
        raise SceneError(f"robot.id: expected a string, got {rid!r}")
    lowest = -1 if "acceleration_lane" in road_t else 0
    robot = RobotObjective(rid, _num(rob, "robot.desired_speed", 0.0, 80.0, default=None),
                           _int(rob, "robot.lane", lowest, lanes - 1, default=None),
                           _num(rob, "robot.aggressiveness", 0.05, 20.0, default=1.0))
    game = _table(data, "game")
    _keys(game, _GAME, "game.")
    players = _int(game, "game.players", 2, 8, default=3)
    knots = _int(game, "game.knots", 5, 60, default=21)
    dt = _num(game, "game.dt", 0.02, 1.0, default=0.15)
    recovery = _int(game, "game.recovery_knots", 0, knots - 1, default=min(SceneConfig.recovery_knots, knots - 1))
    lateral = _num(game, "game.lateral_scale", 1.0, 10.0, default=SceneConfig.lateral_scale)
    est_table = _table(data, "estimator")
    prior, est = _estimator(est_table, limit, width)
    prediction = est_table.get("prediction", SceneConfig.prediction)
    if prediction not in PREDICTIONS:
        raise SceneError(f"estimator.prediction: {prediction!r}; choose one of {list(PREDICTIONS)}")
    game_prediction = est_table.get("game_prediction", SceneConfig.game_prediction)
    if game_prediction not in GAME_PREDICTIONS:
        raise SceneError(f"estimator.game_prediction: {game_prediction!r}; choose one of {list(GAME_PREDICTIONS)}")
    cfg = SceneConfig(name=name, road=road, lanes=lanes, lane_width=width, speed_limit=limit, radius=radius,
                      robot=robot, players=players, n_knots=knots, dt=dt, prior=prior, estimator=est,
                      recovery_knots=recovery, prediction=prediction, lateral_scale=lateral,
                      game_prediction=game_prediction)
    cfg.spec()  # the game's own checks, here rather than at the first observation
    return cfg


def _road(t: dict, lanes: int, width: float) -> Road:
    steps, y_base = [], 0.0
    acc = t.get("acceleration_lane")
    if acc is not None:
        if not isinstance(acc, dict):
            raise SceneError("road.acceleration_lane: expected a table")
        _keys(acc, _ACCEL, "road.acceleration_lane.")
        x_end = _num(acc, "road.acceleration_lane.x_end", -1e6, 1e6, required=True)
        taper = _num(acc, "road.acceleration_lane.taper", 1.0, 1e3, default=60.0)
        x_start = _num(acc, "road.acceleration_lane.x_start", -1e6, 1e6, default=None)
        if x_start is None:
            y_base = -width  # the lane runs from the road's start
        else:
            if x_start > x_end - taper - OPENING_M:
                raise SceneError("road.acceleration_lane: x_start must be before x_end less the taper")
            steps.append(Step(x_start - OPENING_M, x_start, -width))
        steps.append(Step(x_end - taper, x_end, width))
    closures = t.get("closures", [])
    if not isinstance(closures, list):
        raise SceneError("road.closures: expected an array of tables ([[road.closures]])")
    for i, c in enumerate(closures):
        steps += _closure(c, i, width, acc is not None)
    return Road(y_base=y_base, y_max=lanes * width, steps=tuple(steps), lane_width=width)


def _closure(c, i: int, width: float, has_acceleration_lane: bool) -> list[Step]:
    where = f"road.closures[{i}]"
    if not isinstance(c, dict):
        raise SceneError(f"{where}: expected a table")
    _keys(c, _CLOSURE, f"{where}.")
    _int(c, f"{where}.lane", 0, 0, required=True,
         why="only the rightmost lane (0) can be closed: the road model bends its lower edge only")
    a = _num(c, f"{where}.x_start", -1e6, 1e6, required=True)
    b = _num(c, f"{where}.x_end", -1e6, 1e6, required=True)
    taper = _num(c, f"{where}.taper", 1.0, 1e3, default=15.0)
    if not b > a:
        raise SceneError(f"{where}: x_end must be after x_start")
    if has_acceleration_lane:
        raise SceneError(f"{where}: a lane closure beside an acceleration lane is not supported")
    return [Step(a - taper, a, width), Step(b, b + taper, -width)]


def _estimator(t: dict, limit: float | None, width: float) -> tuple[str, EstimatorOptions]:
    _keys(t, _ESTIMATOR, "estimator.")
    prior = t.get("prior", "observed")
    if prior not in ("observed", "fixed"):
        raise SceneError(f"estimator.prior: {prior!r}; choose 'observed' or 'fixed'")
    d = SCENE_FILTER
    opts = replace(
        d,
        prior_speed=_num(t, "estimator.prior_speed", 0.0, 80.0, default=limit if limit else d.prior_speed),
        prior_std=_nums(t, "estimator.prior_std", 3, default=(d.prior_std[0], width, d.prior_std[2])),
        prior_gamma=_num(t, "estimator.prior_aggressiveness", 0.05, 20.0, default=d.prior_gamma),
        measurement_std=_nums(t, "estimator.measurement_std", 4, default=d.measurement_std),
        process_std=_nums(t, "estimator.process_std", 3, default=d.process_std))
    ukf = {k: _num(t, f"estimator.{k}", lo, hi, default=None) for k, lo, hi in
           (("alpha", 1e-3, 1.0), ("beta", 0.0, 10.0), ("kappa", -10.0, 10.0))}
    gate = t.get("gate", d.nis_quantile)
    if gate == "off":
        gate = None
    elif gate is not None:
        gate = _num(t, "estimator.gate", 0.5, 1.0 - 1e-9, default=d.nis_quantile)
    box = t.get("box", "on" if d.sigma_box else "off")
    if box not in ("on", "off"):
        raise SceneError(f"estimator.box: {box!r}; choose 'on' or 'off'")
    if "alphas" in t:
        ukf["alphas"] = _nums(t, "estimator.alphas", 3, default=None)
    if t.get("sigma_iterations", "off") != "off":
        ukf["sigma_iterations"] = _int(t, "estimator.sigma_iterations", 1, 60, default=None)
    if "relinearize" in t:
        ukf["relinearize"] = 0 if t["relinearize"] == "off" else _int(t, "estimator.relinearize", 0, 5)
    if t.get("forgetting", "off") != "off":
        ukf["forgetting"] = _num(t, "estimator.forgetting", 0.5, 1.0 - 1e-9, default=None)
    try:
        opts = apply_settings(opts, {**{k: v for k, v in ukf.items() if v is not None}, "gate": gate,
                                     "box": box == "on"})
    except ValueError as exc:
        raise SceneError(f"estimator: {exc}") from None
    return prior, opts


def _keys(t: dict, known: set, prefix: str) -> None:
    unknown = sorted(set(t) - known)
    if unknown:
        raise SceneError(f"unknown key {prefix}{unknown[0]}" + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else "")
                         + f"; known here: {sorted(known)}")


def _table(d: dict, key: str, required: bool = False) -> dict:
    if key not in d:
        if required:
            raise SceneError(f"missing table [{key}]")
        return {}
    if not isinstance(d[key], dict):
        raise SceneError(f"{key}: expected a table")
    return d[key]


def _scalar(t: dict, where: str, lo, hi, default, required: bool, integer: bool, why: str = ""):
    """The value of key `where` in t, checked to be a number (an integer) in [lo, hi]."""
    key = where.rsplit(".", 1)[-1]
    if key not in t:
        if required:
            raise SceneError(f"missing key {where}")
        return default
    v = t[key]
    kinds = int if integer else (int, float)
    if isinstance(v, bool) or not isinstance(v, kinds) or not np.isfinite(v):
        raise SceneError(f"{where}: expected {'an integer' if integer else 'a number'}, got {v!r}")
    if not lo <= v <= hi:
        raise SceneError(f"{where}: {v} is outside [{lo:g}, {hi:g}]" + (f": {why}" if why else ""))
    return v if integer else float(v)


def _num(t: dict, where: str, lo: float, hi: float, default=None, required: bool = False):
    return _scalar(t, where, lo, hi, default, required, integer=False)


def _int(t: dict, where: str, lo: int, hi: int, default=None, required: bool = False, why: str = ""):
    return _scalar(t, where, lo, hi, default, required, integer=True, why=why)


def _nums(t: dict, where: str, n: int, default):
    key = where.rsplit(".", 1)[-1]
    if key not in t:
        return tuple(default)
    v = t[key]
    if (not isinstance(v, list) or len(v) != n
            or any(isinstance(e, bool) or not isinstance(e, (int, float)) or not np.isfinite(e) or e <= 0 for e in v)):
        raise SceneError(f"{where}: expected {n} positive numbers, got {v!r}")
    return tuple(float(e) for e in v)
