"""The paper's three driving scenarios in SI units, for 2 to 4 players, sampled from a seed.

Lanes are 3.6 m wide, cars are disks of radius 1.1 m, speeds are highway speeds. Player 0 is
the robot. Each scenario gives a `GameSpec` and samples (x0 (M, 4), theta (M, 3)) from a seed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lucidgames.protocol.game import GameSpec, Road

from lucidgames.services.scene.scene_file import SceneConfig, load_scene

LANE = 3.6  # [m]
RADIUS = 1.1  # [m]
SCENARIOS = ("overtaking", "merging", "obstacle")


@dataclass(frozen=True)
class Scenario:
    """A named scenario: spec, sampled initial state x0 (M, 4) and true parameters theta (M, 3)."""

    name: str
    spec: GameSpec
    x0: np.ndarray
    theta: np.ndarray

    @property
    def lane_centres(self) -> np.ndarray:
        r = self.spec.road
        n = int(round((r.y_max - max(r.y_base, 0.0)) / LANE))
        return max(r.y_base, 0.0) + LANE * (np.arange(n) + 0.5)


@lru_cache(maxsize=None)
def builtin_scene(name: str) -> SceneConfig:
    """The scene file of a built-in scenario (services/scenes/NAME.toml): its road, radius and prior."""
    return load_scene(os.path.join(os.path.dirname(__file__), "scenes", f"{name}.toml"))


def _road(name: str) -> Road:
    return builtin_scene(name).road


def _spec(road: Road, M: int) -> GameSpec:
    return GameSpec(radii=(RADIUS,) * M, road=road)


def _car(rng, x: float, x_jitter: float, y: float, y_jitter: float, speeds: tuple[float, float]) -> tuple:
    """A sampled state (x [m], y [m], heading 0, speed [m/s])."""
    return (x + rng.uniform(-x_jitter, x_jitter), y + rng.uniform(-y_jitter, y_jitter), 0.0, rng.uniform(*speeds))


def _others(rng, M: int, x0, theta, starts, lanes, speeds, desired, lane_choice) -> None:
    """Players 2..M-1 from `starts` [(x [m], lane index)]; each keeps its lane or takes
    `lane_choice` as its desired lane."""
    for i in range(2, M):
        gx, ln = starts[i - 2]
        x0[i] = _car(rng, gx, 2.0, lanes[ln], 0.2, speeds)
        theta[i] = (rng.uniform(*desired), lanes[rng.choice([ln, lane_choice])] if lane_choice is not None else lanes[ln],
                    rng.uniform(0.5, 3.0))


def _check_players(M: int):
    if not 2 <= M <= 4:
        raise ValueError(f"players: scenarios are defined for 2 to 4 players, got {M}")


def overtaking(M: int, rng: np.random.Generator) -> Scenario:
    """Three-lane straight highway. The robot starts behind slower traffic in the middle lane
    and wants to go faster; the others cruise in their lanes, some changing lane."""
    _check_players(M)
    road = _road("overtaking")
    lanes = LANE * (np.arange(3) + 0.5)
    x0 = np.zeros((M, 4))
    theta = np.zeros((M, 3))
    x0[0] = _car(rng, 0.0, 0.0, lanes[1], 0.3, (24, 27))
    theta[0] = (rng.uniform(29, 32), lanes[rng.choice([0, 2])], 1.0)
    x0[1] = _car(rng, 14.0, 2.0, lanes[1], 0.3, (21, 25))
    theta[1] = (rng.uniform(20, 26), lanes[1], rng.uniform(0.5, 3.0))
    _others(rng, M, x0, theta, [(6.0, 0), (8.0, 2)], lanes, (21, 25), (20, 26), 1)
    return Scenario("overtaking", _spec(road, M), x0, theta)


def merging(M: int, rng: np.random.Generator) -> Scenario:
    """Two-lane highway with an on-ramp: an acceleration lane below the right lane that ends
    in a 60 m taper (lower edge rising from -3.6 m to 0 between x = 40 m and x = 100 m). The
    robot drives in the right lane; player 1 starts on the ramp and must merge; others drive
    on the highway around them."""
    _check_players(M)
    road = _road("merging")
    lanes = np.array([-0.5 * LANE, 0.5 * LANE, 1.5 * LANE])  # ramp, right, left
    x0 = np.zeros((M, 4))
    theta = np.zeros((M, 3))
    x0[0] = _car(rng, 0.0, 0.0, lanes[1], 0.2, (22, 25))
    # the robot is the fastest: a driver stuck behind it could not show its desired speed
    theta[0] = (rng.uniform(28, 31), lanes[1], 1.0)
    x0[1] = _car(rng, 5.0, 3.0, lanes[0], 0.2, (19, 22))
    theta[1] = (rng.uniform(22, 27), lanes[1], rng.uniform(0.5, 3.0))
    _others(rng, M, x0, theta, [(-10.0, 2), (18.0, 1)], lanes, (22, 26), (22, 28), 2)
    return Scenario("merging", _spec(road, M), x0, theta)


def obstacle(M: int, rng: np.random.Generator) -> Scenario:
    """Two-lane highway whose right lane is blocked by a static obstacle between x = 60 m and
    x = 75 m: the road's lower edge rises by one lane over 15 m before it and falls back
    after it, so the drivable road narrows to the left lane beside the obstacle. The robot
    drives in the left lane; player 1 drives in the right lane and must move over."""
    _check_players(M)
    road = _road("obstacle")
    lanes = LANE * (np.arange(2) + 0.5)
    x0 = np.zeros((M, 4))
    theta = np.zeros((M, 3))
    x0[0] = _car(rng, 0.0, 0.0, lanes[1], 0.2, (20, 23))
    theta[0] = (rng.uniform(25, 28), lanes[1], 1.0)
    x0[1] = _car(rng, 5.0, 3.0, lanes[0], 0.2, (19, 23))
    theta[1] = (rng.uniform(19, 24), lanes[0], rng.uniform(0.5, 3.0))
    _others(rng, M, x0, theta, [(-12.0, 1), (20.0, 1)], lanes, (19, 23), (20, 25), None)
    return Scenario("obstacle", _spec(road, M), x0, theta)


_BUILDERS = {"overtaking": overtaking, "merging": merging, "obstacle": obstacle}


def make_scenario(name: str, players: int, seed: int) -> Scenario:
    """Sample scenario `name` with `players` players from integer `seed`."""
    if name not in _BUILDERS:
        raise ValueError(f"scenario: unknown {name!r}; choose one of {list(SCENARIOS)}")
    return _BUILDERS[name](players, np.random.default_rng(seed))


def sample_scene(scene: SceneConfig, seed: int) -> Scenario:
    """A simulated start on a user's scene: the robot and `scene.players - 1` vehicles in the
    lanes around it near the scene's point of interest (an acceleration lane's opening, a
    closure), speeds and objectives near the speed limit; the robot's objective as the scene
    gives it."""
    rng = np.random.default_rng(seed)
    M = scene.players
    limit = scene.speed_limit or 30.0
    steps = scene.road.steps
    x_ref = steps[0].x_start - 120.0 if steps and steps[0].height > 0 else (steps[0].x_end + 5.0 if steps else 0.0)
    lanes = list(range(scene.lanes))
    if scene.road.y_base < 0 or (steps and steps[0].height < 0):
        lanes = [-1] + lanes  # the acceleration lane
    x0, theta = np.zeros((M, 4)), np.zeros((M, 3))
    robot_lane = scene.robot.lane if scene.robot.lane is not None else lanes[len(lanes) // 2]
    x0[0] = (x_ref, scene.lane_centre(robot_lane), 0.0, rng.uniform(0.75, 0.9) * limit)
    taken = [(x_ref, robot_lane)]
    for i in range(1, M):
        for _ in range(200):
            # with an acceleration lane, vehicle 1 is on it: the merge is what such a scene is for
            lane = -1 if i == 1 and lanes[0] == -1 else int(rng.choice(lanes))
            gx, gy = x_ref + rng.uniform(-30.0, 40.0), scene.lane_centre(lane) + rng.uniform(-0.2, 0.2)
            low = float(scene.road.lower(np.array([gx - 5.0, gx, gx + 5.0]))[0].max())
            on_road = gy - scene.radius >= low and gy + scene.radius <= scene.road.y_max
            if on_road and all(abs(gx - x) > 12.0 for x, ln in taken if ln == lane):
                break
        taken.append((gx, lane))
        x0[i] = (gx, gy, 0.0, rng.uniform(0.7, 0.95) * limit)
        wanted = lane if lane >= 0 else 0  # a ramp car wants onto the highway
        theta[i] = (rng.uniform(0.8, 1.05) * limit, scene.lane_centre(wanted), rng.uniform(0.5, 3.0))
    theta[0] = scene.robot_theta(x0[0])
    return Scenario(scene.name, scene.spec(M), x0, theta)
