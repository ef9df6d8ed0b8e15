"""An estimator slower than the sensor thins its updates and never holds back the control: a
step whose batch, solved ahead, is not in by its deadline ends without it, the steps after it
skip theirs, and its update lands when the batch is in, moved on to that time."""

from __future__ import annotations

import threading
import time

import numpy as np

from tests.inprocess import solve_in_process
from lucidgames.services.coordinator.core import CoordinatorCore
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.sim.simulator import World

SLOW_STEP = 3  # the step whose sigma-point batch outlasts its deadline
DEADLINE_S = 0.8  # [s] roomy for a batch solved in process, one game after another, on a loaded machine
HOLD_S = 3.0  # [s] how much longer than its games that batch takes


def _slow_pool(release: threading.Event):
    def solve(jobs, deadline=None, urgent=False):
        rep = solve_in_process(jobs)
        if any(j.id.startswith(f"s{SLOW_STEP}-") for j in jobs):
            release.wait(HOLD_S)
        return rep
    return solve


def _run(method: str, slow: bool, steps: int = 7):
    sc = make_scenario("merging", 2, 0)
    release = threading.Event()
    pool = _slow_pool(release) if slow else solve_in_process
    core = CoordinatorCore(sc.spec, sc.theta[0], method, pool, theta_true=sc.theta, pipeline=True,
                           deadline_s=DEADLINE_S)
    world, outs = World(sc, 0), []
    for k in range(steps):
        if slow and k == SLOW_STEP + 2:
            release.set()  # the slow batch is let in before this step
            time.sleep(0.05)
        out = core.step(world.observe())
        outs.append(out)
        world.advance(out.u)
    return core, outs


def test_a_batch_that_outlasts_its_step_lands_later_as_the_update_it_would_have_been():
    _, ref = _run("lucidgames", slow=False)
    core, outs = _run("lucidgames", slow=True)
    s = SLOW_STEP
    assert [o.update for o in ref[1:]] == ["done"] * 6
    assert outs[s].update.startswith("deferred")
    assert outs[s + 1].update.startswith("skipped: the estimator is behind")
    assert outs[s + 2].update.startswith(f"done late: step {s}'s")
    assert outs[s + 3].update == "done"  # the next batch went ahead from the step it landed at
    # until the slow step the two runs are one; the control never waited for the slow batch
    # (to 5e-3, not exactly: each game runs on a budget of the deadline, and on a busy machine
    # one run's game may stop a few iterations short of the other's)
    for a, b in zip(ref[: s + 1], outs[: s + 1]):
        np.testing.assert_allclose(a.u, b.u, atol=5e-3)
    assert all(o.control_latency_s < DEADLINE_S for o in outs[s: s + 2])
    # the landed belief is step s's update of the undisturbed run, moved on two knots by the
    # time update (the steps between measured nothing)
    moved = core.est.time_update(ref[s].belief, 2.0)
    np.testing.assert_allclose(outs[s + 2].belief.mean, moved.mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(outs[s + 2].belief.cov, moved.cov, rtol=1e-9, atol=1e-12)
    # between the deferral and the landing the belief stood
    np.testing.assert_array_equal(outs[s + 1].belief.mean, outs[s - 1].belief.mean)


def test_a_robust_plan_whose_batch_is_late_goes_around_the_newest_predictions():
    """The robust plan needs the update; when the batch is not in by the plan's wait, it plans
    around the step before's sigma-point predictions, read a knot on, and keeps its ellipses."""
    _, outs = _run("robust", slow=True, steps=SLOW_STEP + 3)
    s = SLOW_STEP
    assert outs[s].update.startswith("deferred")
    assert outs[s].ellipses is not None and outs[s + 1].ellipses is not None
    assert outs[s].control_latency_s < DEADLINE_S
    # the predictions read on are the step before's, one knot on
    np.testing.assert_allclose(outs[s].sigma_trajectories[..., :-1, :], outs[s - 1].sigma_trajectories[..., 1:, :])
    assert outs[s + 2].update.startswith(f"done late: step {s}'s")
