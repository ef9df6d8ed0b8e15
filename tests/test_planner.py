import numpy as np
import pytest

from tests.inprocess import solve_in_process
from lucidgames.services.estimation.estimator import PAPER_FILTER, Estimator
from lucidgames.services.planning.planner import CHI2_2_95, constant_velocity_predictions, fit_ellipses, robust_keep_out
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.estimation.ukf import UKFOptions, sigma_points
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.solver import solve_game


def test_ellipses_contain_their_sigma_points_and_the_inflation():
    rng = np.random.default_rng(0)
    sp = sigma_points(np.zeros(3), np.diag([4.0, 1.0, 0.25]), UKFOptions())
    pos = rng.normal(size=(sp.points.shape[0], 2, 5, 2)) * [3.0, 0.5]
    inflate = np.array([2.2, 1.0])
    e = fit_ellipses(pos, sp.wm, sp.wc, inflate)
    d = pos - e.centers[None]
    m = np.einsum("sakd,akde,sake->sak", d, e.shapes, d)
    assert np.all(m <= 1.0 + 1e-9)
    # the inflated ellipse keeps every point at least `inflate` inside: points pushed out by
    # the radius along any direction are still inside
    for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        shifted = pos + 0.999 * inflate[None, :, None, None] * np.array([np.cos(ang), np.sin(ang)])
        ds = shifted - e.centers[None]
        assert np.all(np.einsum("sakd,akde,sake->sak", ds, e.shapes, ds) <= 1.0 + 1e-9)
    assert np.all(e.semi_axes >= inflate[:, None, None])


def test_ellipse_is_the_95_percent_level_of_a_wide_sample():
    rng = np.random.default_rng(1)
    S = 2000
    pos = rng.normal(size=(S, 1, 1, 2)) * [2.0, 1.0]
    w = np.full(S, 1.0 / S)
    e = fit_ellipses(pos, w, w, np.zeros(1))
    d = pos - e.centers[None]
    inside = np.einsum("sakd,akde,sake->sak", d, e.shapes, d) <= 1.0
    # with this many samples the farthest point sets the scale, so at least 95 % lie inside
    assert inside.mean() >= 0.95
    assert np.max(e.semi_axes) >= np.sqrt(CHI2_2_95) * 2.0 * 0.9


def test_a_state_known_to_within_its_variances_keeps_95_percent_of_its_futures_in_the_ellipses():
    """Monte Carlo, independent of the linearisation: states drawn from the variances (x, y,
    heading, speed) rolled out at constant velocity; at every knot at least 95 % of the futures
    lie inside the ellipses fitted to agreeing sigma points with that state spread, the radii
    aside. Without the spread, at 3 s most would lie outside."""
    from lucidgames.services.planning.planner import state_spread

    rng = np.random.default_rng(3)
    x = np.array([[20.0, 3.5, 0.02, 25.0], [-10.0, 7.0, 0.0, 30.0]])
    var = np.array([[0.04, 0.04, 0.002, 0.5], [0.01, 0.09, 0.0005, 1.0]])
    N, dt, S = 21, 0.15, 20000
    draws = x[None] + rng.normal(size=(S, 2, 4)) * np.sqrt(var)[None]
    futures = np.stack([constant_velocity_predictions(d, N, dt) for d in draws])[:, :, 1:, :2]  # (S, A, K, 2)
    mean = constant_velocity_predictions(x, N, dt)[None, :, 1:, :2]  # every sigma point agrees
    w = np.array([1.0])
    # 0.945, not 0.95: the share's sampling error over 20000 draws is 0.0015 (3 of them 0.005)
    for extra, least in ((state_spread(x, var, N, dt), 0.945), (None, None)):
        e = fit_ellipses(mean, w, w, np.zeros(2), extra)
        d = futures - e.centers[None]
        share = (np.einsum("sakd,akde,sake->sak", d, e.shapes, d) <= 1.0).mean(0)  # (A, K)
        if least is not None:
            assert np.all(share >= least), share.min()
        else:
            assert np.all(share[:, -1] < 0.5)


def test_robust_plan_respects_the_ellipses():
    sc = make_scenario("obstacle", 2, 0)
    est = Estimator(sc.spec, sc.theta[0])
    b = est.batch(est.space.prior(), sc.x0, 0)
    traj = np.stack([solve_game(j.problem).X for j in b.jobs])
    keep, ell = robust_keep_out(sc.spec, traj, b.sigma.wm, b.sigma.wc)
    theta = est.space.theta(est.space.prior().mean, sc.theta[0])
    sol = solve_game(GameProblem(sc.spec, sc.x0, theta, keep))
    assert sol.solved
    p = sol.X[0, 1:, :2]
    d = p[None] - keep.centers
    m = np.einsum("ktd,ktde,kte->kt", d, keep.shapes, d)
    assert np.all(m >= 1.0 - 1e-5)
    # and the constraint mattered: without it the plan enters an ellipse
    free = solve_game(GameProblem(sc.spec, sc.x0, theta))
    df = free.X[0, 1:, :2][None] - keep.centers
    assert np.min(np.einsum("ktd,ktde,kte->kt", df, keep.shapes, df)) < 1.0


def test_constant_velocity_predictions_are_straight_lines():
    x = np.array([[0.0, 1.0, 0.1, 20.0]])
    X = constant_velocity_predictions(x, 5, 0.5)
    t = 0.5 * np.arange(5)
    np.testing.assert_allclose(X[0, :, 0], 20.0 * np.cos(0.1) * t, atol=1e-9)
    np.testing.assert_allclose(X[0, :, 1], 1.0 + 20.0 * np.sin(0.1) * t, atol=1e-9)


def test_shrunk_ellipses_always_leave_the_minimal_risk_manoeuvre_open():
    from lucidgames.services.planning.planner import Ellipses, shrink_to_admit
    from lucidgames.services.planning.safety import minimal_risk_plan

    sc = make_scenario("overtaking", 2, 0)
    _, X = minimal_risk_plan(sc.spec, np.array([[0.0, 1.8, -0.2, 25.0]]))  # heading into the next lane down
    ref = X[1:, :2]
    c = ref[None].copy() + np.array([1.0, 0.5])  # ellipses sitting on its path
    E = np.tile(np.diag([0.1, 0.1]), (1, 20, 1, 1))
    ell = Ellipses(c, np.full((1, 20, 2), np.sqrt(10.0)), np.tile(np.eye(2), (1, 20, 1, 1)), E)
    out = shrink_to_admit(ell, ref)
    d = ref[None] - out.centers
    m = np.einsum("akd,akde,ake->ak", d, out.shapes, d)
    assert np.all(m >= 1.0)  # the reference is outside every ellipse
    assert np.all(m <= 1.0 + 1e-2)  # and only just: the zone is kept as large as possible
    np.testing.assert_allclose(out.centers, ell.centers)


def test_a_robust_plan_stalled_inside_its_ellipses_is_solved_from_the_minimal_risk_manoeuvre():
    from dataclasses import replace

    from lucidgames.services.coordinator.core import LOOP_SOLVER
    from lucidgames.services.estimation.estimator import Estimator
    from lucidgames.services.planning.planner import escape_start, robust_keep_out
    from lucidgames.services.planning.safety import minimal_risk_plan
    from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions

    NOISY = WorldOptions(world=NOISY_BELIEFS_WORLD)  # the world these seeds' episodes were studied in
    from lucidgames.protocol.game import CostWeights

    # the robot closes in on a slower car in its lane under the prior's wide ellipses; with a
    # smaller proximity zone (eta 2) the SQP started cold stalls on the keep-out violation
    sc = make_scenario("overtaking", 3, 2)
    spec = replace(sc.spec, weights=CostWeights(eta=2.0))
    x0 = World(replace(sc, spec=spec), 2, NOISY).observe().x  # the first observation of that episode
    est = Estimator(spec, sc.theta[0])
    b = est.batch(est.space.prior(), x0, 0)
    res = [solve_game(j.problem, None, LOOP_SOLVER) for j in b.jobs]
    assert res[0].solved
    X = np.stack([r.X if r.solved else res[0].X for r in res])
    U_esc, X_esc = minimal_risk_plan(spec, x0)
    keep, _ = robust_keep_out(spec, X, b.sigma.wm, b.sigma.wc, X_esc[1:, :2])
    pb = GameProblem(spec, x0, est.space.theta(b.sigma.points[0], sc.theta[0]), keep)
    cold = solve_game(pb, None, LOOP_SOLVER)
    assert not cold.solved and cold.max_violation > 1e-2, "the stall is not exercised"
    start = escape_start(X_esc, U_esc, cold)
    d = start[0][0, 1:, :2][None] - keep.centers
    assert np.all(np.einsum("kti,ktij,ktj->kt", d, keep.shapes, d) >= 1.0)  # outside every ellipse
    sol = solve_game(pb, start, LOOP_SOLVER)
    assert sol.solved and sol.max_violation <= LOOP_SOLVER.tol_feasibility
    d = sol.X[0, 1:, :2][None] - keep.centers
    assert np.min(np.einsum("kti,ktij,ktj->kt", d, keep.shapes, d)) >= 1.0 - 1e-3


@pytest.mark.slow
def test_braking_on_the_road_agrees_with_a_rollout_of_the_braking_car():
    from lucidgames.services.planning.planner import BRAKE_DECEL, braking_stays_on_road
    from lucidgames.workers import dynamics

    spec = make_scenario("obstacle", 2, 0).spec
    road, r, tol = spec.road, spec.radii[0], 0.05
    # the closing right lane: a fast car cannot stop before the obstacle at x = 60 m, a slow one can
    assert not braking_stays_on_road(spec, np.array([[0.0, 1.8, 0.0, 25.0]]))
    assert braking_stays_on_road(spec, np.array([[0.0, 1.8, 0.0, 5.0]]))
    assert braking_stays_on_road(spec, np.array([[0.0, 5.4, 0.0, 25.0]]))
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(150):
        x = np.array([rng.uniform(-80.0, 100.0), rng.uniform(r, road.y_max - r), 0.0, rng.uniform(0.0, 30.0)])
        # independently: the unicycle model braking at BRAKE_DECEL, in steps of at most 10 ms, to a stop
        t_stop = x[3] / BRAKE_DECEL
        n = max(1, int(np.ceil(t_stop / 0.01)))
        U = np.zeros((1, n, 2))
        U[..., 1] = -BRAKE_DECEL
        traj = dynamics.rollout(x[None], U, t_stop / n if t_stop > 0 else 0.01)[0]
        margin = min(np.min(traj[:, 1] - r - road.lower(traj[:, 0])[0]), np.min(road.y_max - r - traj[:, 1])) + tol
        if abs(margin) < 1e-3:
            continue  # at the edge the two samplings may differ
        expected = margin > 0
        seen.add(expected)
        # the plan's knots: this state and one that stays on the road whatever it does
        X = np.array([x, [x[0], 5.4, 0.0, 0.0]])
        assert braking_stays_on_road(spec, X) == expected, x
    assert seen == {True, False}


@pytest.mark.slow
def test_the_robust_robot_is_not_pushed_into_a_closing_lane():
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions

    NOISY = WorldOptions(world=NOISY_BELIEFS_WORLD)  # the world these seeds' episodes were studied in

    solve_batch = solve_in_process

    # an obstacle run in which the ellipses of the drivers around it, at the prior's uncertainty,
    # made the robust plan swerve into the right lane, which is blocked 60 m ahead
    sc = make_scenario("obstacle", 3, 19)
    core = CoordinatorCore(sc.spec, sc.theta[0], "robust", solve_batch, theta_true=sc.theta)
    world = World(sc, 19, NOISY)
    lane_edge = sc.spec.road.lane_width  # between the right lane and the robot's, the left
    fallbacks = 0
    for _ in range(10):
        out = core.step(world.observe())
        world.advance(out.u)
        fallbacks += out.robust_fallback
        assert np.min(out.plan[:, 1]) > lane_edge, out.plan[:, 1]
    assert fallbacks < 10  # the ellipses were in force on most steps


@pytest.mark.slow
def test_a_robot_with_no_plan_for_two_steps_plans_around_where_the_others_head():
    """Side by side 14 m before the obstacle's lane closes, at 25 m/s: neither car can drop 2.2 m
    behind the other in time, so no joint plan exists. After two steps without one, the robot
    plans alone around the driver's constant-velocity prediction (taken only if it passes the
    check) and keeps its lane; without the stuck fallback it has only the minimal-risk manoeuvre."""
    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.core import CoordinatorCore

    sc = make_scenario("obstacle", 2, 0)
    x0 = np.array([[46.0, 5.4, 0.0, 25.0], [46.0, 1.8, 0.0, 25.0]])

    def run(stuck_steps):
        core = CoordinatorCore(sc.spec, sc.theta[0], "prior", solve_in_process, stuck_steps=stuck_steps)
        outs = []
        for k in range(3):
            x = x0 + np.array([25.0 * sc.spec.dt * k, 0.0, 0.0, 0.0])
            outs.append(core.step(Observation("demo", k, sc.spec.dt * k, x)))
        return outs

    with_it = run(2)
    assert [o.plan_status == "solved" for o in with_it] == [False] * 3
    assert [o.stuck_fallback for o in with_it] == [False, True, True]
    last = with_it[-1]
    assert last.fallback == "" and abs(last.plan[-1, 1] - 5.4) < 0.5  # its own lane, the plan's end
    without = run(0)
    assert not any(o.stuck_fallback for o in without) and without[-1].fallback.startswith("minimal-risk")


def test_stuck_steps_must_be_a_non_negative_integer():
    from lucidgames.services.coordinator.core import CoordinatorCore

    sc = make_scenario("obstacle", 2, 0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="stuck_steps"):
            CoordinatorCore(sc.spec, sc.theta[0], "robust", lambda jobs: None, stuck_steps=bad)


@pytest.mark.slow
def test_reselection_keeps_the_plan_of_lower_potential_and_leaves_the_prior_driven_equilibrium():
    """Overtaking seed 4: the plan warm-started from the first, prior-driven steps stays on
    an equilibrium of higher potential than a cold start finds once the estimates moved. The
    cold start goes alone, beside the steps that follow, and RESELECT_LAG steps on it
    warm-starts a second plan game beside that step's own."""
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.coordinator.reselect import RESELECT_LAG
    from lucidgames.services.dispatch.report import BatchReport
    from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions
    from lucidgames.workers.dynamics import shift_plan

    NOISY = WorldOptions(world=NOISY_BELIEFS_WORLD)  # the world these seeds' episodes were studied in
    from lucidgames.protocol.messages import GameResult

    seen, jobs_seen, calls = {}, {}, []

    def solve_batch(jobs):
        calls.append([j.id for j in jobs])
        res = {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
               for j in jobs}
        seen.update(res)
        jobs_seen.update({j.id: j for j in jobs})
        return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)

    sc = make_scenario("overtaking", 3, 4)
    # the seed's belief under the paper's filter is what leaves a lower equilibrium to switch to
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, theta_true=sc.theta, reselect_steps=1,
                           estimator=PAPER_FILTER)
    world = World(sc, 4, NOISY)
    switched = compared = 0
    followed = None
    for _ in range(20):
        obs = world.observe()
        out = core.step(obs)
        world.advance(out.u)
        if followed is not None:
            # the step after a reselection: the estimator's games start from the plan taken
            sigma = [j for i, j in jobs_seen.items() if i.startswith(f"s{obs.step}-")]
            assert sigma and all(np.array_equal(j.warm_start[0], followed) for j in sigma)
        followed = out.prediction if out.reselected else None
        warm, again = seen.get(f"p{obs.step}"), seen.get(f"p{obs.step}-reselect")
        if again is None:
            continue
        # started from the cold start of RESELECT_LAG steps before, shifted to this state
        cold = seen[f"p{obs.step - RESELECT_LAG}-cold"]
        start = shift_plan(cold.X, cold.U, sc.spec.dt, RESELECT_LAG)
        np.testing.assert_array_equal(jobs_seen[f"p{obs.step}-reselect"].warm_start[0], start[0])
        compared += 1
        assert warm is not None and np.isfinite(warm.potential) and np.isfinite(again.potential)
        kept, other = (again, warm) if np.array_equal(out.prediction, again.X) else (warm, again)
        np.testing.assert_array_equal(out.prediction, kept.X)
        # flagged when the kept one is another equilibrium: a car more than a radius apart
        assert out.reselected == (kept is again and np.max(np.abs(again.X - warm.X)[..., :2]) > 1.1)
        if other.solved:
            # the plan followed is the lower one (to a relative 1e-9: on a near tie the two
            # are one equilibrium to the solver's precision, and the warm one is kept)
            assert kept.solved and kept.potential <= other.potential + 1e-9 * abs(other.potential)
        switched += out.reselected
    assert all(len(c) == 1 for c in calls if any(i.endswith("-cold") for i in c))  # never in a step's batch
    assert compared >= 20 - 2 - RESELECT_LAG  # from the second step's cold start on, every step compared
    assert switched > 0  # the lower equilibrium was another one, at least once


def test_a_cold_start_is_taken_its_lag_of_steps_on_with_the_knots_between_and_only_then():
    """The reselection's bookkeeping, on games solved in process: a cold start begun at step n
    is the candidate of step n + RESELECT_LAG alone, shifted by the knots its observation
    times are apart; one never taken is dropped once it is older; the shifted start is the
    cold solution moved on those knots."""
    from lucidgames.protocol.messages import GameJob
    from lucidgames.services.coordinator.core import LOOP_SOLVER
    from lucidgames.services.coordinator.games import Games
    from lucidgames.services.coordinator.reselect import RESELECT_LAG, Reselection, rewarmed
    from lucidgames.workers.dynamics import shift_plan

    sc = make_scenario("merging", 2, 0)
    spec, games = sc.spec, Games(sc.spec, solve_in_process)
    pb = GameProblem(spec, sc.x0, sc.theta)
    r = Reselection(every=1)
    assert not r.due(0) and r.due(1) and r.due(40) and not r.due(41)  # over the first 40 steps only
    dt = spec.dt
    r.start(GameJob("p5-cold", pb, None, LOOP_SOLVER), 5, 5 * dt, games)
    r.start(GameJob("p6-cold", pb, None, LOOP_SOLVER), 6, 6 * dt, games)
    assert r.take(5 + RESELECT_LAG - 1, 6 * dt, dt) is None  # too early: kept
    # a missed observation between: three knots on, not RESELECT_LAG
    c = r.take(5 + RESELECT_LAG, 8 * dt, dt)
    assert c is not None and c.result.id == "p5-cold" and c.knots == 3 and c.usable(spec.n_knots)
    assert c.report.games == 1 and set(c.report.results) == {"p5-cold"}  # counted where it lands
    job = rewarmed(GameJob("p7", pb, None, LOOP_SOLVER), c, games)
    assert job.id == "p7-reselect" and job.problem is pb
    np.testing.assert_array_equal(job.warm_start[0], shift_plan(c.result.X, c.result.U, dt, 3)[0])
    assert r.take(6 + RESELECT_LAG + 1, 9 * dt, dt) is None  # p6's step passed: dropped
    r.start(GameJob("p10-cold", pb, None, LOOP_SOLVER), 10, 10 * dt, games)
    late = r.take(10 + RESELECT_LAG, (10 + spec.n_knots - 1) * dt, dt)
    assert late is not None and late.result.solved and not late.usable(spec.n_knots)  # past its horizon


def test_reselect_steps_must_be_a_non_negative_integer():
    from lucidgames.services.coordinator.core import CoordinatorCore

    sc = make_scenario("obstacle", 2, 0)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="reselect_steps"):
            CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", lambda jobs: None, reselect_steps=bad)


def test_a_robust_plan_past_its_deadline_is_replaced_by_the_previous_plan_shifted():
    """The plan solved in the coordinator has a budget ending at 0.95 of the step's deadline:
    with a deadline far too short for it, the step follows the previous plan, shifted a knot,
    instead of publishing late."""
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.sim.simulator import World

    solve_batch = solve_in_process

    sc = make_scenario("merging", 3, 1)
    core = CoordinatorCore(sc.spec, sc.theta[0], "robust", solve_batch, theta_true=sc.theta)
    world = World(sc, 1)
    out = core.step(world.observe())
    assert out.plan_status == "solved"
    world.advance(out.u)
    core.clock.deadline_s = 1e-3
    assert core.clock.local_options(core.solver).time_limit_s == core.solver.time_limit_s  # no step under way yet
    late = core.step(world.observe())
    assert late.plan_status == "missed_deadline"
    # the previous plan one knot on: where it had the robot from its second knot
    assert late.plan.shape == out.plan.shape
    np.testing.assert_allclose(late.plan[:-1, :2], out.plan[1:, :2], atol=1e-9)
