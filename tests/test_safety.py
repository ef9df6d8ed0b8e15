"""The robot stays on the road: every plan is checked by the coordinator before it steers, a
plan is read at the time of each observation, the minimal-risk manoeuvre brakes in the lane,
and no observation can take the scene away."""

from dataclasses import replace

import numpy as np
import pytest

from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.messages import Observation
from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.coordinator.checks import MAX_AHEAD_S
from lucidgames.services.coordinator.core import CoordinatorCore
from lucidgames.services.dispatch.report import BatchReport
from lucidgames.services.planning.safety import PLAN_FRESH_S, TimedPlan, check_plan, leaves_road, minimal_risk, tracking_control
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.sim.simulator import World
from lucidgames.workers import dynamics
from lucidgames.workers.solver import solve_game
from tests.inprocess import results_of, solve_in_process


def _solved(name="merging", players=3, seed=1):
    sc = make_scenario(name, players, seed)
    return sc, solve_game(GameProblem(sc.spec, sc.x0, sc.theta))


def test_a_solved_plan_passes_and_each_kind_of_bad_plan_is_refused_for_its_reason():
    sc, sol = _solved()
    assert sol.solved and check_plan(sc.spec, sc.x0, sol.X, sol.U) is None
    X, U = sol.X.copy(), sol.U.copy()
    moved = sc.x0.copy()
    moved[0, 0] += 1.0
    assert "start" in check_plan(sc.spec, moved, X, U)
    fast = U.copy()
    fast[0, 3, 1] = sc.spec.bounds.accel_max + 0.5
    assert "bounds" in check_plan(sc.spec, sc.x0, X, fast)
    # controls that turn hard while the states claim straight on: not a rollout
    turn = U.copy()
    turn[0, :, 0] = sc.spec.bounds.yaw_rate_max
    assert "rollout" in check_plan(sc.spec, sc.x0, X, turn)
    # a rollout that is consistent but leaves the road
    off = U.copy()
    off[0, :, 0] = sc.spec.bounds.yaw_rate_max
    X_off = dynamics.rollout(sc.x0, off, sc.spec.dt)
    assert "off the road" in check_plan(sc.spec, sc.x0, X_off, off)
    # the others predicted onto the robot's own path
    into = X.copy()
    into[1, 5:, :2] = X[0, 5:, :2]
    U_into = U.copy()
    assert check_plan(sc.spec, sc.x0, into, U_into) is not None
    assert "NaN" in check_plan(sc.spec, sc.x0, np.full_like(X, np.nan), U)


def test_a_plan_of_the_robot_alone_is_checked_against_the_others_at_constant_velocity():
    from lucidgames.services.planning.planner import plan_constant_velocity

    sc = make_scenario("merging", 3, 1)
    sol, pred = plan_constant_velocity(sc.spec, sc.x0, sc.theta[0], None, SolverOptions())
    assert sol.solved and check_plan(sc.spec, sc.x0, sol.X, sol.U) is None
    # the same plan with a vehicle parked where the robot goes
    x = sc.x0.copy()
    x[1] = [sol.X[0, 10, 0], sol.X[0, 10, 1], 0.0, 0.0]
    assert "disk" in check_plan(sc.spec, x, sol.X, sol.U)


def test_a_timed_plan_gives_its_controls_over_the_hold_and_none_past_its_horizon():
    U = np.arange(20 * 2, dtype=float).reshape(20, 2)
    p = TimedPlan(10.0, np.zeros((21, 4)), U, 0.15)
    # held for no time: the control of the knot the time falls in
    assert np.array_equal(p.control_over(10.0, 0.0), U[0])
    assert np.array_equal(p.control_over(10.1, 0.0), U[0])  # a 0.1 s sensor: still the first knot
    assert np.array_equal(p.control_over(10.2, 0.0), U[1])
    assert np.array_equal(p.control_over(10.3, 0.0), U[2])  # 2 knots to round-off
    assert p.control_over(10.0 + 20 * 0.15, 0.15) is None and p.control_over(9.9, 0.15) is None
    # held until the next observation: the plan's own control over one knot, else the mean over the hold
    assert np.array_equal(p.control_over(10.0, 0.15), U[0])
    np.testing.assert_allclose(p.control_over(10.0, 0.2), (0.15 * U[0] + 0.05 * U[1]) / 0.2)
    np.testing.assert_allclose(p.control_over(10.1, 0.1), (0.05 * U[0] + 0.05 * U[1]) / 0.1)
    np.testing.assert_allclose(p.control_over(10.0 + 19 * 0.15, 1.0), U[19])  # the horizon ends the mean


def test_the_minimal_risk_manoeuvre_brakes_in_the_lane_and_hard_behind_a_near_car():
    sc = make_scenario("overtaking", 2, 0)
    spec = sc.spec
    x = np.array([[0.0, 5.4, 0.1, 25.0], [200.0, 9.0, 0.0, 20.0]])  # lanes centred at 1.8, 5.4, 9.0 m
    u, X = minimal_risk(spec, x)
    assert u[1] < 0 and u[1] >= spec.bounds.accel_min and abs(u[0]) <= spec.bounds.yaw_rate_max
    assert u[0] < 0  # turning back along the road
    assert np.all(np.diff(X[:, 3]) <= 1e-12) and np.all(X[:, 3] >= 0.0)  # slowing down, never backwards
    assert abs(X[-1, 2]) < abs(x[0, 2])
    low, _ = spec.road.lower(X[:, 0])
    assert np.all(X[:, 1] - spec.radii[0] >= low) and np.all(X[:, 1] + spec.radii[0] <= spec.road.y_max)
    # a car 15 m ahead in the lane, standing: as hard as the bounds allow
    near = np.array([[0.0, 5.4, 0.0, 25.0], [15.0, 5.4, 0.0, 0.0]])
    assert minimal_risk(spec, near)[0][1] == spec.bounds.accel_min
    stopped = np.array([[0.0, 5.4, 0.0, 0.0], [200.0, 9.0, 0.0, 20.0]])
    assert np.array_equal(minimal_risk(spec, stopped)[0], [0.0, 0.0])  # stands still
    # past the upper edge: back toward the road while braking
    out = np.array([[0.0, 10.5, 0.0, 20.0], [200.0, 5.4, 0.0, 20.0]])
    assert minimal_risk(spec, out)[0][0] < 0


def _liar(every: int, lie_u=(0.4, 2.0)):
    """A pool whose answer to the plan's game is, every `every` steps, a lie: status
    max_iterations, violation 0, the robot turning and accelerating, rolled out through the
    dynamics; the other games it solves."""
    seen = []

    def solve_batch(jobs, deadline=None, urgent=False):
        res = results_of(jobs)
        for j in jobs:
            step = int(j.id[1:].split("-")[0]) if j.id.startswith("p") else -1
            if step >= 0 and step % every == 0:
                M, N = j.problem.spec.n_players, j.problem.spec.n_knots
                U = np.zeros((M, N - 1, 2))
                U[0] = lie_u
                X = dynamics.rollout(j.problem.x0, U, j.problem.spec.dt)
                res[j.id] = replace(res[j.id], status="max_iterations", X=X, U=U, max_violation=0.0)
                seen.append(step)
        return BatchReport(res, len(jobs), 0, 0, 0.0)

    return solve_batch, seen


def test_an_unsolved_answer_never_steers_the_robot_and_is_counted():
    sc = make_scenario("merging", 3, 1)
    solve_batch, lied = _liar(every=2)
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, theta_true=sc.theta)
    world = World(sc, 1)
    outs, robot = [], []
    for _ in range(40):
        out = core.step(world.observe())
        world.advance(out.u)
        outs.append(out)
        robot.append(world.x[0].copy())
    lie_steps = set(lied)
    assert len(lie_steps) >= 15
    for o in outs:
        if o.step in lie_steps:
            assert o.plan_status == "max_iterations" and o.fallback and o.unsolved >= 1
            assert not np.allclose(o.u, [0.4, 2.0])
    # the robot's true disk stays on the road the whole way
    road, r = sc.spec.road, sc.spec.radii[0]
    robot = np.array(robot)
    low, _ = road.lower(robot[:, 0])
    assert np.all(robot[:, 1] - r >= low - 0.05) and np.all(robot[:, 1] + r <= road.y_max + 0.05)


def test_without_a_new_plan_the_newest_checked_one_is_read_at_the_observation_time_then_minimal_risk():
    """A 0.1 s sensor against 0.15 s knots: every plan after the first is refused; the first one
    steers at the time of each observation while it is fresh, then the robot brakes in its lane."""
    sc = make_scenario("merging", 2, 1)

    def solve_batch(jobs, deadline=None, urgent=False):
        rep = solve_in_process(jobs)
        return replace(rep, results={i: replace(r, status="max_iterations") for i, r in rep.results.items()})

    # the first plan is solved here (no batch yet), every later one rides in a refused batch
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, theta_true=sc.theta, stuck_steps=0,
                           reselect_steps=0)
    x = sc.x0.copy()
    out0 = core.step(Observation("demo", 0, 0.0, x))
    assert out0.fallback == "" and out0.plan_status == "solved"
    plan = core.steering
    outs = []
    for k in range(1, 10):
        t = 0.1 * k
        xk = x.copy()
        xk[:, 0] += xk[:, 3] * t
        outs.append(core.step(Observation("demo", k, t, xk)))
    for k, o in enumerate(outs, start=1):
        t = 0.1 * k
        if t <= PLAN_FRESH_S + 1e-9:
            assert o.fallback.startswith("previous plan")
            # the plan's controls over the 0.1 s until the next observation
            # (the core's hold is the difference of two observation times: equal to round-off)
            # and corrected toward the plan where the robot (here straight on) has left it
            np.testing.assert_allclose(o.u, tracking_control(sc.spec, plan, t, 0.1, xk[0]), rtol=1e-12, atol=1e-12)
            assert o.u[1] == plan.control_over(t, 0.1)[1]
            assert plan.control_over(t, 0.1) is not None
        else:
            assert o.fallback.startswith("minimal-risk") and o.u[1] < 0


def test_a_plan_mid_swerve_is_finished_past_its_freshness_while_braking_would_leave_the_road():
    """A checked plan read 0.75 s on (past PLAN_FRESH_S) while the robot heads steeply at the
    edge, so that braking from there would take it off the road: the plan keeps steering (its
    counter-steer); from the same age with the robot straight in its lane, the robot brakes."""
    spec = make_scenario("overtaking", 2, 0).spec
    N = spec.n_knots
    U = np.zeros((N - 1, 2))
    U[:5, 0], U[5:10, 0] = -0.3, 0.3  # toward the right edge and back
    X = dynamics.rollout(np.array([[0.0, 5.4, 0.0, 25.0]]), U[None], spec.dt)[0]
    core = CoordinatorCore(spec, np.array([25.0, 5.4, 1.0]), "constant-velocity", solve_in_process)
    core.steering = TimedPlan(0.0, X, U, spec.dt)
    t = 5 * spec.dt
    other = [300.0, 9.0, 0.0, 25.0]
    steep = np.array([[X[5, 0], 2.4, -0.27, 25.0], other])  # 1.3 m inside the edge at 6.7 m/s toward it
    assert leaves_road(spec, minimal_risk(spec, steep)[1])
    u, _, why = core.interim_for(steep, t)
    assert why.startswith("previous plan") and "finishing its manoeuvre" in why
    np.testing.assert_allclose(u, tracking_control(spec, core.steering, t, spec.dt, steep[0]))
    u, _, why = core.interim_for(np.array([[X[5, 0], 5.4, 0.0, 25.0], other]), t)
    assert why.startswith("minimal-risk")
    assert core.interim_for(steep, (N - 1) * spec.dt + 0.01)[2].startswith("minimal-risk")  # never past its horizon


def test_an_observation_far_ahead_is_refused_and_the_next_real_one_is_taken():
    sc = make_scenario("merging", 2, 1)
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_in_process, theta_true=sc.theta)
    world = World(sc, 1)
    for _ in range(3):
        obs = world.observe()
        world.advance(core.step(obs).u)
    obs = world.observe()
    with pytest.raises(ValueError, match="ahead of this coordinator's clock"):
        core.step(replace(obs, step=obs.step + 9998, t=obs.t + 598.85))  # 9,999 steps and 599 s on
    out = core.step(obs)  # the real one, after the refusal
    assert out.step == obs.step and out.plan_status == "solved"
    assert MAX_AHEAD_S <= 5.0  # a few periods, as documented


def test_a_deadline_that_follows_the_sensor_is_a_share_of_the_observed_period():
    import time

    from lucidgames.services.coordinator.state import GAMES_SHARE, StepClock

    clock = StepClock(None, 0.85)
    t0 = time.monotonic() - 10.0
    clock.start(t0)
    assert clock.deadline_s_now is None and clock.games_due is None  # no period observed yet
    first = StepClock(None, 0.85, first_period_s=0.15)
    first.start(t0)
    assert abs(first.deadline_s_now - 0.85 * 0.15) < 1e-9  # the period assumed until one is observed
    for k in range(1, 8):
        clock.start(t0 + 0.1 * k)
    assert abs(clock.deadline_s_now - 0.085) < 1e-9  # 0.85 of a 0.1 s sensor's period
    assert abs(clock.games_due - (t0 + 0.7 + GAMES_SHARE * 0.085)) < 1e-9
    clock.start(t0 + 0.7 + 5.0)  # one long silence does not move the median of the last five
    assert abs(clock.deadline_s_now - 0.085) < 1e-9
    fixed = StepClock(0.13, 0.85)
    fixed.start(t0)
    assert fixed.deadline_s_now == 0.13  # a fixed deadline stands
    with pytest.raises(ValueError, match="deadline_share"):
        StepClock(None, 1.5)


def test_with_lead_a_plan_starts_where_the_robot_will_be_when_its_control_arrives():
    """At a sensor's pace the control reaches the robot one latency after its observation: the
    plan starts from the measured state moved on by the median of the last latencies (the robot
    under the control it applies, the others straight on); in lock-step, from the measured one."""
    sc = make_scenario("merging", 2, 1)
    core = CoordinatorCore(sc.spec, sc.theta[0], "prior", solve_in_process, theta_true=sc.theta, lead=True)
    world = World(sc, 1)
    obs0 = world.observe()
    out = core.step(obs0)
    np.testing.assert_array_equal(out.plan[0], np.asarray(obs0.x)[0])  # no latency measured yet
    world.advance(out.u)
    applied, lead = out.u.copy(), float(np.median(core.latencies))
    assert lead > 0
    obs = world.observe()
    out2 = core.step(obs)
    U = np.zeros((2, 2))
    U[0] = applied
    np.testing.assert_allclose(out2.plan[0], dynamics.step(np.asarray(obs.x), U, lead)[0], atol=1e-12)
    assert np.linalg.norm(out2.plan[0, :2] - np.asarray(obs.x)[0, :2]) > 0.0
    plain = CoordinatorCore(sc.spec, sc.theta[0], "prior", solve_in_process, theta_true=sc.theta)
    np.testing.assert_array_equal(plain.step(Observation("demo", 0, 0.0, sc.x0)).plan[0], sc.x0[0])


@pytest.mark.parametrize("period", [0.05, 0.1, 0.15, 0.2])
def test_the_minimal_risk_manoeuvre_turns_back_before_the_edge_held_over_a_sensors_period(period):
    """From a lane change toward the edge, taken over by the manoeuvre, its control recomputed
    every period and applied one period late (integrated at 5 ms): the robot's disk stays on
    the road from every state from which a turn at the yaw-rate bound, begun one period late,
    straightens it short of the edge (the others cannot be saved by any law)."""
    spec = make_scenario("overtaking", 2, 0).spec
    r, w_max = spec.radii[0], spec.bounds.yaw_rate_max
    checked = 0
    for v in (12.0, 20.0, 28.0, 36.0):
        for heading in (-0.02, -0.06, -0.1, -0.14):
            for room in (0.5, 1.0, 2.0, 3.0):  # [m] from the disk's edge to the road's edge
                lat = v * abs(heading)  # [m/s] toward the edge
                if lat * 2 * period + v * heading ** 2 / (2 * w_max) > 0.8 * room:
                    continue  # beyond what any law held over the period could save
                checked += 1
                s = np.array([0.0, r + room, heading, v])
                u, low_y = np.zeros(2), np.inf
                for k in range(int(round(4.0 / period))):
                    nxt = minimal_risk(spec, np.array([s, [500.0, 9.0, 0.0, v]]))[0]  # seen now, applied a period on
                    for _ in range(int(round(period / 0.005))):
                        s = dynamics.step(s, u, 0.005)
                        low_y = min(low_y, s[1])
                    u = nxt
                assert low_y - r >= -0.05, (v, heading, room, low_y - r)
                assert s[3] < v and (abs(s[2]) < 0.03 or s[3] < 2.0), (v, heading, room, s)  # braking, straight or stopping
    assert checked >= 20


def test_the_minimal_risk_manoeuvre_brakes_hard_for_a_lane_that_closes_and_moves_over_if_it_must():
    """A robot at 20 m/s in a right lane that starts closing 30 m ahead (a 20 m taper) would not
    stop short of it at 3 m/s^2: it brakes as hard as the bounds allow, its disk on the road the
    whole way; with the taper starting 15 m ahead even that is too late, and it moves over too."""
    from lucidgames.services.scene.scene_file import parse_scene

    def spec_closing_at(x_start):
        return parse_scene({"road": {"lanes": 2, "lane_width": 3.5, "closures": [
            {"lane": 0, "x_start": x_start, "x_end": 200.0, "taper": 20.0}]}}).spec(2)

    x = np.array([[0.0, 1.75, 0.0, 20.0], [300.0, 5.25, 0.0, 20.0]])
    spec = spec_closing_at(50.0)
    u, X = minimal_risk(spec, x)
    assert u[1] == spec.bounds.accel_min and not leaves_road(spec, X)
    near = spec_closing_at(35.0)
    u, X = minimal_risk(near, x)
    assert u[1] == near.bounds.accel_min and u[0] > 0 and X[-1, 1] > 1.75 + 0.5
    far = np.array([[-400.0, 1.75, 0.0, 20.0], [300.0, 5.25, 0.0, 20.0]])  # the closure far beyond its stop
    u, X = minimal_risk(spec, far)
    assert u[1] == -3.0 and abs(u[0]) < 1e-9 and np.allclose(X[:, 1], 1.75)


def test_the_minimal_risk_manoeuvre_does_not_brake_in_front_of_a_faster_car_close_behind():
    """Braking with a car 8 m behind at 24 m/s would have it run into the robot: the robot takes
    that car's speed instead. The same car 150 m back, or a near car ahead as well, and it brakes."""
    sc = make_scenario("overtaking", 2, 0)
    spec = sc.spec
    behind = np.array([[100.0, 5.4, 0.0, 21.0], [90.0, 5.4, 0.0, 24.0]])
    u, X = minimal_risk(spec, behind)
    assert u[1] > 0 and u[1] <= spec.bounds.accel_max
    assert abs(X[-1, 3] - 24.0) < 1e-9  # at the follower's speed by the horizon's end, not past it
    follower = behind[1, 0] + 24.0 * spec.dt * np.arange(spec.n_knots)
    assert np.all(X[:, 0] - follower > 2 * spec.radii[0])  # it never comes within the radii
    far = behind.copy()
    far[1, 0] = -50.0
    assert minimal_risk(spec, far)[0][1] < 0
    slower = behind.copy()
    slower[1, 3] = 15.0  # it would not catch up with the robot braking: the robot brakes as if alone
    assert np.array_equal(minimal_risk(spec, slower)[0], minimal_risk(spec, behind[:1])[0])
    closing = behind.copy()
    closing[1, 3] = 19.0  # slower than the robot, but would catch up with it braking: down to 19 m/s, no lower
    uc, Xc = minimal_risk(spec, closing)
    assert uc[1] < 0 and np.min(Xc[:, 3]) >= 19.0 - 1e-9
    ahead = np.vstack([behind, [[112.0, 5.4, 0.0, 0.0]]])  # and a stopped car 12 m ahead
    assert minimal_risk(replace(spec, radii=(spec.radii[0],) * 3), ahead)[0][1] == spec.bounds.accel_min


def test_a_vehicle_left_out_of_the_game_is_checked_against_and_braked_for():
    """Two players a game: the nearest car is in it, a car standing 35 m ahead in the robot's
    lane is not. The game's plan drives on into it; the coordinator's check refuses that plan
    for the car out of the game, and the robot brakes as hard as the bounds allow."""
    from lucidgames.services.coordinator.tracking import TrackedCoordinator
    from lucidgames.services.scene.scene_file import parse_scene

    scene = parse_scene({"road": {"lanes": 2, "lane_width": 3.5}, "game": {"players": 2}})
    x = np.array([[0.0, 1.75, 0.0, 20.0], [-30.0, 5.25, 0.0, 20.0], [35.0, 1.75, 0.0, 0.0]])
    ids = ("robot", "beside", "stopped")
    tc = TrackedCoordinator(scene, "prior", solve_in_process)
    out = tc.step(Observation("s", 0, 0.0, x, ids=ids))
    assert out.in_game == ("robot", "beside") and "stopped" in dict(out.out_of_game)
    assert out.fallback.startswith("minimal-risk") and "a vehicle out of the game's predicted disk" in out.fallback, out.fallback
    assert out.u[1] == scene.spec(2).bounds.accel_min
    # the same car out of the way, in the other lane far ahead: the plan steers
    x[2] = [35.0, 5.25, 0.0, 20.0]
    x[1] = [-20.0, 5.25, 0.0, 20.0]
    tc = TrackedCoordinator(scene, "prior", solve_in_process)
    assert tc.step(Observation("s", 0, 0.0, x, ids=ids)).fallback == ""
