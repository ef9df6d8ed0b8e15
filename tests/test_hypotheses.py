"""The mixture over driver hypotheses: its weights move to the hypothesis that generated the
data, from made-up predictions and from the real game on simulated and straight traffic."""

from dataclasses import replace

import numpy as np
import pytest

from lucidgames.protocol.messages import GameResult, Observation
from lucidgames.services.dispatch import BatchReport
from lucidgames.services.hypotheses import CONSTANT_VELOCITY, GAME, HYPOTHESES, DriverMixture, MixtureOptions
from lucidgames.services.scenarios import Scenario
from lucidgames.services.scene import load_scene
from lucidgames.services.simulator import World
from lucidgames.services.tracking import TrackedCoordinator
from lucidgames.workers.sqp import solve_game

DT, N = 0.15, 21


def _accelerating(x0, v0, a, t0):
    """Positions (N, 2) from time t0 on of a car at x0 + v0 t + a t^2 / 2 in a straight lane."""
    t = t0 + DT * np.arange(N)
    return np.stack([x0 + v0 * t + 0.5 * a * t ** 2, np.full(N, 2.0)], -1)


@pytest.mark.parametrize("truth", [GAME, CONSTANT_VELOCITY])
def test_the_weights_move_to_the_hypothesis_that_generated_the_data(truth):
    """Two made-up hypotheses for one car: "game" says it accelerates at 1 m/s^2, constant
    velocity that it holds 20 m/s. The car does one of them; after 3 s its hypothesis holds
    almost all the weight, and the blend is near its prediction."""
    mix = DriverMixture(DT)
    a_true = 1.0 if truth == GAME else 0.0
    for k in range(20):
        t = k * DT
        here = _accelerating(0.0, 20.0, a_true, t)[0]
        w = mix.observe("car", t, here)
        v_now = 20.0 + a_true * t
        hyps = {GAME: np.c_[_accelerating(here[0], v_now, 1.0, 0.0), np.zeros((N, 2))],
                CONSTANT_VELOCITY: np.c_[_accelerating(here[0], v_now, 0.0, 0.0), np.zeros((N, 2))]}
        mix.remember("car", t, hyps)
    assert w[HYPOTHESES.index(truth)] > 0.95
    blended = mix.blend("car", hyps)
    assert np.max(np.abs(blended[:, :2] - hyps[truth][:, :2])) < 0.05 * np.max(np.abs(hyps[GAME] - hyps[CONSTANT_VELOCITY]))


def test_the_weights_of_a_new_car_are_the_priors_and_none_falls_below_the_floor():
    mix = DriverMixture(DT, MixtureOptions(floor=0.02, prior_game=0.3))
    np.testing.assert_allclose(mix.weights("new"), [0.02 + 0.96 * 0.3, 0.02 + 0.96 * 0.7])
    mix.remember("c", 0.0, {GAME: np.zeros((N, 2)), CONSTANT_VELOCITY: np.full((N, 2), 100.0)})
    w = mix.observe("c", DT, np.zeros(2))
    assert w.sum() == pytest.approx(1.0) and w.min() == pytest.approx(0.02)
    with pytest.raises(ValueError):
        MixtureOptions(floor=0.6)


def _local(jobs, deadline=None):
    res = {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
           for j in jobs}
    return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)


def _highway(**changes):
    import os

    scene = load_scene(os.path.join(os.path.dirname(__file__), "..", "deploy", "scenes", "highway.toml"))
    return replace(scene, prediction="mixture", prior="fixed", players=2, **changes)


def test_on_steady_traffic_constant_velocity_wins_and_on_the_games_own_traffic_the_game_does():
    """The tracked coordinator with the mixture and the real game. A car that holds 24 m/s in
    its lane while the prior's desired speed is 30 m/s: the game predicts it speeds up, constant
    velocity does not, and constant velocity wins. A car that wants 30 m/s, starts at 22 m/s and
    drives the joint game of the paper's world: the game (at the prior, here its true
    parameters) predicts its acceleration, and the game wins."""
    scene = _highway(estimator=replace(_highway().estimator, prior_speed=30.0))
    lane0, lane1 = scene.lane_centre(0), scene.lane_centre(1)
    tc = TrackedCoordinator(scene, "lucidgames", _local)
    for k in range(25):
        t = k * DT
        x = np.array([[30.0 * t, lane0, 0.0, 30.0], [15.0 + 24.0 * t, lane1, 0.0, 24.0]])
        tc.step(Observation("s", k, t, x, ids=("robot", "steady")))
    assert tc.mixture.weights("steady")[HYPOTHESES.index(CONSTANT_VELOCITY)] > 0.8

    sc = Scenario("accelerating", scene.spec(2), np.array([[0.0, lane0, 0.0, 30.0], [20.0, lane1, 0.0, 22.0]]),
                  np.array([[30.0, lane0, 1.0], [30.0, lane1, scene.estimator.prior_gamma]]))
    world = World(sc, 1)
    tc = TrackedCoordinator(replace(scene, robot=replace(scene.robot, desired_speed=30.0, lane=0)), "lucidgames",
                            _local)
    for _ in range(25):
        out = tc.step(replace(world.observe(), ids=("robot", "keen")))
        world.advance(out.u)
    assert tc.mixture.weights("keen")[HYPOTHESES.index(GAME)] > 0.8
