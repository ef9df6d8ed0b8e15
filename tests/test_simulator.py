"""The simulated worlds: how the drivers act."""

import numpy as np
import pytest

from lucidgames.protocol.game import GameProblem
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions
from lucidgames.workers import dynamics
from lucidgames.workers.solver import solve_game

QUIET = dict(dynamics_std=(0.0, 0.0, 0.0, 0.0))


def _next_state_of_the_joint_game(sc, x, u_robot, solver):
    sol = solve_game(GameProblem(sc.spec, x, sc.theta), None, solver)
    u = sol.U[:, 0].copy()
    u[0] = u_robot
    return dynamics.step(x, u, sc.spec.dt)


def test_the_paper_world_moves_every_driver_by_the_joint_game_at_the_true_parameters():
    sc = make_scenario("merging", 3, 1)
    w = World(sc, 1, WorldOptions(**QUIET))
    x, u_robot = w.x.copy(), np.array([0.01, 0.5])
    w.advance(u_robot)
    want = _next_state_of_the_joint_game(sc, x, u_robot, w.opts.solver)
    np.testing.assert_allclose(w.x, want, atol=1e-12)


def test_in_the_noisy_beliefs_world_each_driver_plays_its_own_game_and_departs_from_the_joint_one():
    sc = make_scenario("merging", 3, 1)
    w = World(sc, 1, WorldOptions(world=NOISY_BELIEFS_WORLD, **QUIET))
    x, u_robot = w.x.copy(), np.array([0.01, 0.5])
    w.advance(u_robot)
    want = _next_state_of_the_joint_game(sc, x, u_robot, w.opts.solver)
    np.testing.assert_allclose(w.x[0], want[0], atol=1e-12)  # the robot applies what it was given
    assert np.max(np.abs(w.x[1:] - want[1:])) > 1e-6  # the drivers' noisy objectives moved them otherwise


def test_an_unknown_world_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match="noisy-beliefs"):
        WorldOptions(world="papr")
