import numpy as np
import pytest

from tests.inprocess import solve_in_process
from lucidgames.protocol.messages import GameResult
from lucidgames.services.estimation.estimator import PAPER_FILTER, Estimator, EstimatorOptions
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.workers import dynamics
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.solver import solve_game


def _solve_all(jobs):
    return {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options)) for j in jobs}


def _recovery_start():
    """merging, 2 players, seed 4, the prior belief: (scenario, estimator, belief, rng, x0,
    the prior's absolute error)."""
    sc = make_scenario("merging", 2, 4)
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions())
    belief = est.space.prior()
    return sc, est, belief, np.random.default_rng(0), sc.x0.copy(), np.abs(belief.mean - sc.theta[1])


@pytest.mark.slow
def test_estimator_recovers_parameters_from_data_generated_with_them():
    sc, est, belief, rng, x, first = _recovery_start()
    spec = sc.spec
    failed = solves = 0
    for step in range(1, 30):
        sol = solve_game(GameProblem(spec, x, sc.theta))  # every player plays the true game
        u = sol.U[:, 0]
        x_next = dynamics.step(x, u, spec.dt) + rng.normal(0, 0.01, size=x.shape)
        b = est.batch(belief, x, step)
        res = est.finish(b, _solve_all(b.jobs), x_next)
        assert res.updated
        failed += res.failed
        solves += len(b.jobs)
        belief = res.belief
        x = x_next
    assert failed <= 0.1 * solves  # the policy absorbs a few non-converged sigma points
    err = np.abs(belief.mean - sc.theta[1])
    assert err[0] / sc.theta[1, 0] < 0.02, (belief.mean, sc.theta[1])  # speed within 2 %
    assert err[1] < 0.25  # lane within 0.25 m
    assert err[0] < first[0] / 5 and err[1] < first[1] / 5
    assert np.all(np.linalg.eigvalsh(belief.cov) > 0)


def test_failed_sigma_point_solves_follow_the_policy():
    sc = make_scenario("obstacle", 3, 0)
    est = Estimator(sc.spec, sc.theta[0])
    belief = est.space.prior()
    x = sc.x0
    b = est.batch(belief, x, 1)
    full = _solve_all(b.jobs)
    assert full[b.jobs[0].id].solved
    bad_already = sum(not r.solved for r in full.values())  # hard cold sigma games may not converge
    x_next = dynamics.step(x, np.zeros((3, 2)), sc.spec.dt)
    # some non-central sigma points lost: update still happens, no NaN, failures counted
    part = {k: v for i, (k, v) in enumerate(full.items()) if i not in (2, 5)}
    part[b.jobs[7].id] = GameResult(b.jobs[7].id, "max_iterations", full[b.jobs[7].id].X, full[b.jobs[7].id].U)
    r = est.finish(b, part, x_next)
    assert r.updated and r.failed >= 3 and r.failed <= 3 + bad_already
    assert np.all(np.isfinite(r.belief.mean)) and np.all(np.isfinite(r.belief.cov))
    assert np.all(np.linalg.eigvalsh(r.belief.cov) > 0)
    # the central sigma point lost: time update only, the belief is the predicted one
    no_centre = {k: v for k, v in full.items() if k != b.jobs[0].id}
    r = est.finish(b, no_centre, x_next)
    assert not r.updated and r.failed == 1 + bad_already
    np.testing.assert_allclose(r.belief.mean, belief.mean, atol=1e-9)
    # the time update: a random walk adds Q; with forgetting the prior's diagonal covariance,
    # discounted and Q added, is capped back at the prior's variances
    expected = belief.cov + est.Q if est.opts.forgetting is None else belief.cov
    np.testing.assert_allclose(r.belief.cov, expected, atol=1e-9)
    # nothing at all came back
    r = est.finish(b, {}, x_next)
    assert not r.updated and r.failed == len(b.jobs) and np.all(np.isfinite(r.trajectories))


def test_sigma_points_are_projected_to_valid_parameters_before_solving():
    sc = make_scenario("merging", 3, 0)
    # a random walk alone: forgetting would cap the belief at the prior's spread
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(forgetting=None))
    belief = est.space.prior()
    wide = type(belief)(belief.mean, belief.cov * 100.0)  # sigma points far outside the box
    b = est.batch(wide, sc.x0, 1)
    for j in b.jobs:
        th = j.problem.theta
        assert np.all(th[1:, 2] >= est.opts.gamma_min) and np.all(th[1:, 0] >= 0)
    assert np.any(b.sigma.points[:, 2] < 0), "the filter keeps the unprojected points"


def test_each_parameter_kind_gets_its_own_spread_and_a_widened_belief_the_full_one():
    """alphas (1, 0.3, 0.3): each agent's desired-speed direction sits sqrt(q) standard
    deviations out as alpha 1 puts it, its lane and aggressiveness directions 0.3 of that (the
    Mahalanobis distance of a point from the mean); after a gate's widening all sit as alpha 1."""
    from dataclasses import replace

    sc = make_scenario("merging", 3, 0)
    est = Estimator(sc.spec, sc.theta[0], replace(PAPER_FILTER, alphas=(1.0, 0.3, 0.3)))
    belief = est.space.prior()
    q = est.space.q
    for wide, expect in ((False, np.tile([1.0, 0.3, 0.3], q // 3)), (True, np.ones(q))):
        b = est.batch(replace(belief, wide=wide), sc.x0, 1)
        d = b.sigma.points[1:q + 1] - b.sigma.points[0]
        dist = np.sqrt(np.einsum("ij,jk,ik->i", d, b.metric, d))
        np.testing.assert_allclose(dist, expect * np.sqrt(q), rtol=1e-9)


def test_the_warm_sigma_games_but_the_central_one_get_the_capped_iterations_and_a_capped_one_warms_the_next():
    """sigma_iterations 3: at a step with warm starts every game but the central one is capped
    at 3 SQP iterations, the central one and any cold one keep the solver's budget; a game
    stopped at its cap with a finite iterate still warms the next step's (`stopped_short`)."""
    from dataclasses import replace

    from lucidgames.protocol.solution import SolveStatus
    from lucidgames.services.coordinator.core import LOOP_SOLVER
    from lucidgames.services.coordinator.games import Games, stopped_short

    sc = make_scenario("merging", 3, 0)
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(sigma_iterations=3), LOOP_SOLVER)
    belief = est.space.prior()
    first = est.batch(belief, sc.x0, 0)
    assert all(j.options.max_iterations == LOOP_SOLVER.max_iterations for j in first.jobs)  # cold: uncapped
    games = Games(sc.spec, solve_in_process)
    rep, warm = games.sigma(first, shift=0)
    starts = list(warm.starts)
    starts[1] = None  # one direction starts cold
    b = est.batch(belief, sc.x0, 1, starts, warm.points)
    caps = [j.options.max_iterations for j in b.jobs]
    assert caps[0] == LOOP_SOLVER.max_iterations and caps[1] == LOOP_SOLVER.max_iterations
    assert set(caps[2:]) == {3}
    assert all(j.options.max_iterations == LOOP_SOLVER.max_iterations
               for j in Estimator(sc.spec, sc.theta[0], EstimatorOptions(), LOOP_SOLVER).batch(
                   belief, sc.x0, 1, starts, warm.points).jobs)  # off by default
    with pytest.raises(ValueError, match="sigma_iterations"):
        EstimatorOptions(sigma_iterations=0)
    # a game stopped at its cap with a finite iterate warms the next step's
    job = b.jobs[2]
    short = GameResult.from_solution(job.id, solve_game(job.problem, None, replace(job.options, max_iterations=1)))
    assert short.status == SolveStatus.MAX_ITERATIONS.value
    assert stopped_short(short) and not short.solved


def test_forgetting_discounts_old_information_and_never_knows_less_than_the_prior():
    """forgetting lambda: the covariance gap knots on is P / lambda^gap + gap Q, each variance at
    most the prior's; the sigma points spread that covariance. Without it, P + gap Q."""
    sc = make_scenario("merging", 3, 0)
    plain = Estimator(sc.spec, sc.theta[0], EstimatorOptions(forgetting=None))
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(forgetting=0.9))
    prior = est.space.prior()
    sharp = type(prior)(prior.mean, prior.cov * 1e-4)
    for gap in (1, 2.5):
        np.testing.assert_allclose(est.time_update(sharp, gap).cov, sharp.cov / 0.9 ** gap + gap * est.Q, rtol=1e-9)
        np.testing.assert_allclose(plain.time_update(sharp, gap).cov, sharp.cov + gap * plain.Q, rtol=1e-9)
    # a belief as wide as the prior stays as wide, not wider
    np.testing.assert_allclose(np.diag(est.time_update(prior, 3).cov), np.diag(prior.cov), rtol=1e-9)
    b = est.batch(sharp, sc.x0, 1)
    d = b.sigma.points - b.sigma.wm @ b.sigma.points
    np.testing.assert_allclose((b.sigma.wc[:, None] * d).T @ d, est.predicted_cov(sharp.cov, 1), rtol=1e-7, atol=1e-12)
    with pytest.raises(ValueError, match="forgetting"):
        EstimatorOptions(forgetting=1.0)


def test_sigma_lanes_stay_where_the_road_is_on_every_scenario():
    # the lowest lane centre a car can hold, found independently on a dense grid of the road
    for name in ("overtaking", "merging", "obstacle"):
        sc = make_scenario(name, 3, 0)
        road, r = sc.spec.road, max(sc.spec.radii)
        px = np.linspace(-200.0, 400.0, 60001)  # 1 cm apart
        lowest = float(np.min(road.lower(px)[0]))
        assert abs(road.lowest() - lowest) < 1e-6, name
        est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(forgetting=None))  # uncapped, as above
        belief = est.space.prior()
        b = est.batch(type(belief)(belief.mean, belief.cov * 100.0), sc.x0, 1)
        lanes = np.concatenate([j.problem.theta[1:, 1] for j in b.jobs])
        assert lanes.min() == lowest + r and lanes.max() == road.y_max - r, name
    # the obstacle's road rises and falls back: its edge is never below y_base (it was taken
    # as y_base minus the fall, a lane below the road)
    assert make_scenario("obstacle", 3, 0).spec.road.lowest() == 0.0


def _stuck_run(gate: bool, steps: int, alpha: float = 1.0):
    """An agent cruising alone at its desired speed, believed 7 m/s faster with 1 m/s std:
    every sigma point accelerates at the bound, so the prediction cannot tell them apart."""
    from lucidgames.services.estimation.ukf import UKFOptions

    sc = make_scenario("overtaking", 2, 0)
    spec = sc.spec
    x = sc.x0.copy()
    x[1] = [x[0, 0] + 60.0, sc.theta[1, 1], 0.0, sc.theta[1, 0]]  # far ahead, in its lane, at speed
    opts = EstimatorOptions(ukf=UKFOptions(alpha=alpha), **({} if gate else {"nis_quantile": None}))
    est = Estimator(spec, sc.theta[0], opts)
    mean = sc.theta[1].copy()
    mean[0] += 7.0
    belief = type(est.space.prior())(mean, np.diag([1.0, 0.1, 0.1]) ** 2)
    inflated = []
    for step in range(1, steps + 1):
        sol = solve_game(GameProblem(spec, x, sc.theta))
        u = sol.U[:, 0]
        x_next = dynamics.step(x, u, spec.dt)
        b = est.batch(belief, x, step)
        res = est.finish(b, _solve_all(b.jobs), x_next)
        inflated.append(res.inflated)
        belief, x = res.belief, x_next
    return belief, inflated, sc.theta[1, 0]


@pytest.mark.slow
def test_innovation_gate_widens_a_belief_stuck_where_the_prediction_is_flat():
    stuck, none_inflated, v = _stuck_run(gate=False, steps=12)
    gated, inflated, _ = _stuck_run(gate=True, steps=12)
    assert all(i == () for i in none_inflated)
    assert inflated[0] == (1,), "the first implausible innovation widens the agent's block"
    # without the gate the mean barely moves: every sigma point predicted the same control
    assert abs(stuck.mean[0] - v) > 5.0, stuck.mean
    assert abs(gated.mean[0] - v) < 0.5, gated.mean
    assert gated.cov[0, 0] <= EstimatorOptions().prior_std[0] ** 2  # never wider than the prior


@pytest.mark.slow
def test_with_a_narrow_spread_the_batch_after_the_gate_widens_spreads_its_points_as_alpha_1():
    """alpha 0.1 puts the points 0.17 standard deviations out: a widened block alone leaves them
    all on the bound (the belief stayed 7 m/s off after 12 steps), so the batch after a widening
    spreads them as alpha 1 does, and the ones after it are narrow again."""
    from lucidgames.services.estimation.ukf import UKFOptions

    gated, inflated, v = _stuck_run(gate=True, steps=12, alpha=0.1)
    assert inflated[0] == (1,) and abs(gated.mean[0] - v) < 0.5, gated.mean
    assert not gated.wide and inflated[-1] == ()
    sc = make_scenario("overtaking", 2, 0)
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(ukf=UKFOptions(alpha=0.1)))
    b = est.space.prior()
    spread = {w: np.ptp(est.batch(type(b)(b.mean, b.cov, w), sc.x0, 0).sigma.points[:, 0]) for w in (False, True)}
    np.testing.assert_allclose(spread[True] / spread[False], 10.0, rtol=1e-6)


def test_invalid_gate_options_are_refused_by_name():
    import pytest
    with pytest.raises(ValueError, match="nis_quantile"):
        EstimatorOptions(nis_quantile=1.5)
    with pytest.raises(ValueError, match="inflation_max"):
        EstimatorOptions(inflation_max=0.5)


def test_a_far_moved_belief_solves_its_central_game_first_and_starts_the_others_there():
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions

    NOISY = WorldOptions(world=NOISY_BELIEFS_WORLD)  # the world these seeds' episodes were studied in

    sc = make_scenario("merging", 2, 4)
    calls = []

    def solve_batch(jobs):
        calls.append(list(jobs))
        return solve_in_process(jobs)

    # no cold plan of the reselection in the batches: their sizes are what is counted
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, theta_true=sc.theta, reselect_steps=0,
                           estimator=PAPER_FILTER)
    world = World(sc, 4, NOISY)
    sizes = []
    for k in range(6):
        calls.clear()
        out = core.step(world.observe())
        world.advance(out.u)
        sizes.append([len(c) for c in calls])
        if k == 0:
            plan = out.prediction
        if k == 1:
            # the step-0 plan is the game of step 1's central sigma point: every sigma game starts there
            sigma = [j for j in calls[0] if j.id.startswith("s")]
            assert len(sigma) == 2 * 3 + 1
            assert all(j.warm_start is not None and np.array_equal(j.warm_start[0], plan) for j in sigma)
        if len(calls) == 2:
            central = calls[0][0]
            first = solve_game(central.problem, central.warm_start, central.options, central.warm_duals)
            restarted = [j for j in calls[1] if j.id.startswith("s") and j.warm_start is not None
                         and np.array_equal(j.warm_start[0], first.X)]
            assert restarted, "no sigma game was started from the central one"
    n = 2 * 3 + 1
    # step 0 plans only; step 1's games start from its plan, one call with the plan of step 1;
    # the first update moves the belief far from where step 1's games were solved: step 2's
    # central game goes first
    assert sizes[0] == [] and sizes[1] == [n + 1] and sizes[2] == [1, n], sizes
    # once the belief settles the batch is one call again, sigma games and plan together
    assert sizes[-1] == [n + 1], sizes
    assert out.belief is not None and np.all(np.isfinite(out.belief.mean))


def test_robust_step_one_takes_up_the_sigma_games_of_step_zero():
    """Robust: step 0 solves the prior's sigma games at x0 for the ellipses, and step 1 (no
    update yet) measures from x0 with the same belief: the same games, started where step 0
    ended them, so already converged."""
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.dispatch.report import BatchReport
    from lucidgames.services.sim.simulator import NOISY_BELIEFS_WORLD, World, WorldOptions

    NOISY = WorldOptions(world=NOISY_BELIEFS_WORLD)  # the world these seeds' episodes were studied in

    sc = make_scenario("merging", 2, 4)
    calls = []

    def solve_batch(jobs):
        sols = {j.id: solve_game(j.problem, j.warm_start, j.options, j.warm_duals) for j in jobs}
        calls.append([(j, sols[j.id]) for j in jobs])
        res = {i: GameResult.from_solution(i, s) for i, s in sols.items()}
        return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)

    core = CoordinatorCore(sc.spec, sc.theta[0], "robust", solve_batch, theta_true=sc.theta, estimator=PAPER_FILTER)
    world = World(sc, 4, NOISY)
    world.advance(core.step(world.observe()).u)
    step0 = {j.id.split("-")[1]: s for c in calls for j, s in c}
    calls.clear()
    out = core.step(world.observe())
    step1 = [(j, s) for c in calls for j, s in c if j.id.startswith("s")]
    assert len(step1) == 2 * 3 + 1
    for j, s in step1:
        np.testing.assert_array_equal(j.warm_start[0], step0[j.id.split("-")[1]].X)
        assert s.solved and s.iterations == 0
    assert out.belief is not None and np.all(np.isfinite(out.belief.mean))


def test_central_first_follows_the_distance_of_the_central_start():
    sc = make_scenario("merging", 2, 4)
    est = Estimator(sc.spec, sc.theta[0])
    belief = est.space.prior()
    cold = est.batch(belief, sc.x0, 1)
    assert cold.central_first and all(np.isinf(cold.warm_distance))
    sol = solve_game(cold.jobs[0].problem)
    start = ((sol.X, sol.U), None)
    n = len(cold.jobs)
    same = est.batch(belief, sc.x0, 2, [start] * n, cold.sigma.points)
    assert not same.central_first and same.warm_distance[0] < 1e-6
    moved = type(belief)(belief.mean + 4.0 * np.sqrt(np.diag(belief.cov)), belief.cov)
    far = est.batch(moved, sc.x0, 3, [start] * n, cold.sigma.points)
    assert far.central_first
    # rewarm: a job nearer to the central point than to its own start takes the central's
    re = far.rewarm(GameResult.from_solution(far.jobs[0].id, sol))
    assert all(a <= b for a, b in zip(re.warm_distance, far.warm_distance))
    assert any(a < b for a, b in zip(re.warm_distance, far.warm_distance))


@pytest.mark.slow
def test_the_estimator_measures_across_missed_observations():
    """Every other observation lost: each update measures two steps of every sigma point's
    controls against the observation two steps on, and still recovers the parameters."""
    sc, est, belief, rng, x, first = _recovery_start()
    spec = sc.spec
    for step in range(2, 60, 2):
        x_next = x
        for _ in range(2):  # the drivers replan at every step, observed or not
            u = solve_game(GameProblem(spec, x_next, sc.theta)).U[:, 0]
            x_next = dynamics.step(x_next, u, spec.dt) + rng.normal(0, 0.01, size=x.shape)
        b = est.batch(belief, x, step, gap=2)
        assert b.gap == 2
        res = est.finish(b, _solve_all(b.jobs), x_next)
        assert res.updated
        belief, x = res.belief, x_next
    err = np.abs(belief.mean - sc.theta[1])
    assert err[0] / sc.theta[1, 0] < 0.02, (belief.mean, sc.theta[1])  # speed within 2 %
    assert err[1] < 0.25 and err[0] < first[0] / 5 and err[1] < first[1] / 5


def test_a_gap_past_max_gap_steps_is_a_time_update_only():
    import pytest
    sc = make_scenario("merging", 2, 0)
    est = Estimator(sc.spec, sc.theta[0], EstimatorOptions(max_gap_steps=3, forgetting=None))
    belief = est.space.prior()
    assert est.bridges(1) and est.bridges(3) and est.bridges(0.67) and not est.bridges(4) and not est.bridges(0)
    with pytest.raises(ValueError, match="gap of 4 steps"):
        est.batch(belief, sc.x0, 4, gap=4)
    narrow = type(belief)(belief.mean, 0.25 * belief.cov)
    later = est.time_update(narrow, 7)
    np.testing.assert_array_equal(later.mean, belief.mean)
    np.testing.assert_allclose(later.cov, narrow.cov + 7 * est.Q, atol=1e-12)
    # however long the silence, no variance grows past the prior's
    never = est.time_update(narrow, 1e12)
    np.testing.assert_allclose(np.diag(never.cov), np.diag(belief.cov), rtol=1e-12)
    with pytest.raises(ValueError, match="max_gap_steps"):
        EstimatorOptions(max_gap_steps=0)
    with pytest.raises(ValueError, match="past the horizon"):
        Estimator(sc.spec, sc.theta[0], EstimatorOptions(max_gap_steps=sc.spec.n_knots))


def test_the_coordinator_bridges_short_gaps_and_restarts_after_long_ones():
    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.dispatch.report import BatchReport

    sc = make_scenario("merging", 2, 1)
    calls = []

    def solve_batch(jobs):
        calls.append(len(jobs))
        res = _solve_all(jobs)
        return BatchReport(res, len(jobs), 0, 0, 0.0)

    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, estimator=PAPER_FILTER)
    n_sigma = 2 * core.est.space.q + 1
    x = sc.x0.copy()
    seen = {}
    for step in range(15):
        u = solve_game(GameProblem(sc.spec, x, sc.theta)).U[:, 0]
        if step in (0, 1, 3, 13, 14):
            before = (core.belief.mean.copy(), core.belief.cov.copy())
            calls.clear()
            core.step(Observation("", step, step * sc.spec.dt, x))
            seen[step] = (list(calls), before, (core.belief.mean.copy(), core.belief.cov.copy()))
        x = dynamics.step(x, u, sc.spec.dt)
    assert seen[0][0] == []  # the first step only plans (in-process)
    # steps 1 and 3 (a gap of 2): one measurement update each, the plan riding in the batch
    assert sum(seen[1][0]) == n_sigma + 1 and sum(seen[3][0]) == n_sigma + 1
    assert not np.allclose(seen[3][2][0], seen[3][1][0])
    # a gap of 10 > max_gap_steps: no games for the estimator, the covariance grows by 10 Q
    calls13, (m0, c0), (m1, c1) = seen[13]
    assert calls13 == []
    np.testing.assert_array_equal(m1, m0)
    np.testing.assert_allclose(c1, c0 + 10 * core.est.Q, atol=1e-9)
    # and the next step measures again from the state of step 13
    assert sum(seen[14][0]) == n_sigma + 1


def _fine_episode(sc, seconds: float, sub: float = 0.05):
    """The paper's world, noise-free: every player follows the joint game at the true parameters,
    replanned every knot; the states every `sub` s, exact under the zero-order hold."""
    from lucidgames.protocol.solution import SolverOptions
    from lucidgames.workers.layout import shift_duals

    spec, x, warm = sc.spec, sc.x0.copy(), (None, None)
    per = int(round(spec.dt / sub))
    ts, xs = [0.0], [x.copy()]
    for k in range(int(round(seconds / spec.dt))):
        sol = solve_game(GameProblem(spec, x, sc.theta), warm[0], SolverOptions(tol_stationarity=1e-3, max_iterations=40),
                         warm[1])
        u = sol.U[:, 0]
        for j in range(1, per + 1):
            xs.append(dynamics.step(x, u, j * sub))
            ts.append(round(k * spec.dt + j * sub, 9))
        x = xs[-1]
        warm = (dynamics.shift_plan(sol.X, sol.U, spec.dt), shift_duals(sol.dual_dynamics, sol.dual_inequality, spec.n_knots))
    return np.array(ts), np.array(xs)


def _estimate_from(sc, ts, xs, every: int, t_scale: float = 1.0):
    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.core import CoordinatorCore

    solve_batch = solve_in_process

    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, reselect_steps=0)
    for n, i in enumerate(range(0, len(ts), every)):
        out = core.step(Observation("", n, ts[i] * t_scale, xs[i]))
    est = out.belief.mean.reshape(-1, 3)
    return np.abs(est[:, 0] - sc.theta[1:, 0]) / sc.theta[1:, 0]


@pytest.mark.slow
def test_observations_at_0_1_s_estimate_as_well_as_at_the_knot_period():
    """One episode observed every 0.15 s (the knots) and every 0.1 s: with t used, the desired
    speed is estimated as well from either; taking the 0.1 s samples as knots (t ignored) is not."""
    sc = make_scenario("merging", 2, 3)
    ts, xs = _fine_episode(sc, 4.5)
    at_knots = _estimate_from(sc, ts, xs, 3)
    at_tenth = _estimate_from(sc, ts, xs, 2)
    mistimed = _estimate_from(sc, ts, xs, 2, t_scale=1.5)  # each 0.1 s sample stamped as a knot later
    assert at_knots.max() < 0.05  # the knot-period estimate itself is good
    assert at_tenth.max() <= max(1.5 * at_knots.max(), 0.01)
    assert mistimed.max() > 3 * at_tenth.max()  # the check above can fail: timing matters


def test_an_observation_whose_time_does_not_advance_is_refused_and_changes_nothing():
    import pytest

    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.core import CoordinatorCore

    sc = make_scenario("overtaking", 2, 0)
    core = CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None)
    core.step(Observation("", 0, 1.0, sc.x0))
    for t in (1.0, 0.5):
        with pytest.raises(ValueError, match="is not after the previous observation's 1.0 s"):
            core.step(Observation("", 1, t, sc.x0))
    assert core.prev_step == 0 and core.prev_t == 1.0
    core.step(Observation("", 1, 1.1, sc.x0))  # a later one is taken
    assert core.prev_t == 1.1


def test_observations_that_would_wedge_a_scene_are_refused_and_the_estimate_is_a_clean_runs():
    """Step 2^64-1, t = 1e12, a speed of 1e9 m/s, y = 1e6 m, a teleport: each refused with a
    message and never taken as the baseline, so the episode estimates exactly as a clean run."""
    import pytest

    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.sim.simulator import World

    solve_batch = solve_in_process

    def episode(attack: bool):
        sc = make_scenario("merging", 2, 1)
        world, core = World(sc, 1), CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch)
        refused = []
        for k in range(8):
            obs = world.observe()
            if attack and k in (3, 5):
                bad = [Observation("", 2**64 - 1, obs.t, obs.x), Observation("", obs.step, 1e12, obs.x)]
                for row, col, value in ((1, 3, 1e9), (1, 1, 1e6), (0, 0, obs.x[0, 0] + 500.0)):
                    x = obs.x.copy()
                    x[row, col] = value
                    bad.append(Observation("", obs.step, obs.t, x))
                for b in bad:
                    with pytest.raises(ValueError) as err:
                        core.step(b)
                    refused.append(str(err.value))
            out = core.step(obs)
            world.advance(out.u)
        return out.belief, refused

    clean, _ = episode(False)
    attacked, refused = episode(True)
    assert len(refused) == 10
    assert any("send reset" in r for r in refused) and any("speed 1e+09" in r for r in refused)
    assert any("off the road" in r for r in refused) and any("moved" in r for r in refused)
    np.testing.assert_array_equal(attacked.mean, clean.mean)
    np.testing.assert_array_equal(attacked.cov, clean.cov)


def test_a_batch_that_cannot_be_started_ahead_fails_no_step():
    """If the next step's batch cannot be built when a step ends, the step still answers and
    the next one builds its batch itself (here the estimator refuses once, then works)."""
    import threading

    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.dispatch.report import BatchReport
    from lucidgames.services.sim.simulator import World

    sc = make_scenario("merging", 2, 0)
    one_at_a_time = threading.Lock()  # the solver's workspaces are not to be shared by two threads

    def solve_batch(jobs, deadline=None, urgent=False):
        with one_at_a_time:
            res = {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
                   for j in jobs}
        return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)

    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_batch, theta_true=sc.theta, pipeline=True)
    real, refused = core.est.batch, []

    def refuse(*a, **k):
        refused.append(1)
        raise np.linalg.LinAlgError("not positive definite")

    core.est.batch = refuse  # when the first step ends
    world = World(sc, 0)
    outs = []
    for _ in range(3):
        outs.append(core.step(world.observe()))
        world.advance(outs[-1].u)
        core.est.batch = real
    assert refused and [o.update for o in outs[1:]] == ["done", "done"]
    assert core.steps_ahead == 1  # the second step's batch was built at its observation, the third's ahead


def test_each_agents_nis_is_its_innovation_against_its_block_of_the_innovation_covariance():
    """Against a Kalman filter's own figures on a linear model: for z = H theta + noise the
    unscented update's innovation covariance is H P H' + R exactly, so each agent's NIS is
    nu' (H P H' + R)^-1 nu over its block of the measurement."""
    from lucidgames.services.estimation.ukf import UKFOptions, measurement_update, sigma_points

    sc = make_scenario("merging", 3, 0)
    est = Estimator(sc.spec, sc.theta[0])
    rng = np.random.default_rng(2)
    q, m = 6, 8  # two agents: 3 parameters and 4 measured states each
    H = rng.normal(size=(m, q))
    A = rng.normal(size=(q, q))
    P = A @ A.T + np.eye(q)
    mu = rng.normal(size=q)
    R = np.diag(rng.uniform(0.1, 1.0, m))
    sp = sigma_points(mu, P, UKFOptions())
    z = H @ mu + rng.normal(size=m)
    upd = measurement_update(sp, sp.points @ H.T, z, R)
    S = H @ P @ H.T + R
    nu = z - H @ mu
    want = [float(nu[b] @ np.linalg.solve(S[b, b], nu[b])) for b in (slice(0, 4), slice(4, 8))]
    np.testing.assert_allclose(est.nis(z - upd.predicted, upd.innovation_cov), want, rtol=1e-9)


@pytest.mark.slow
def test_the_update_says_when_it_learnt_nothing_of_a_driver_on_a_bound():
    """The stuck run's agent (believed 7 m/s faster: every sigma point accelerates at the bound):
    its first update removes almost none of the speed's variance. The same agent believed near
    its truth, its controls off the bounds: the update removes a real share, and its NIS is
    plausible."""
    sc = make_scenario("overtaking", 2, 0)
    spec = sc.spec
    x = sc.x0.copy()
    # far ahead, in its lane, 1.5 m/s below its speed: it accelerates, but not at the bound
    x[1] = [x[0, 0] + 60.0, sc.theta[1, 1], 0.0, sc.theta[1, 0] - 1.5]
    est = Estimator(spec, sc.theta[0], EstimatorOptions(nis_quantile=None))
    sol = solve_game(GameProblem(spec, x, sc.theta))
    assert 0.5 < sol.U[1, 0, 1] < 0.6 * spec.bounds.accel_max
    x_next = dynamics.step(x, sol.U[:, 0], spec.dt)
    infos = {}
    for name, shift in (("stuck", 7.0), ("near", 0.5)):
        mean = sc.theta[1].copy()
        mean[0] += shift
        belief = type(est.space.prior())(mean, np.diag([1.0, 0.1, 0.1]) ** 2)
        b = est.batch(belief, x, 1)
        res = est.finish(b, _solve_all(b.jobs), x_next)
        assert res.nis.shape == (1,) and res.information.shape == (1, 3)
        assert np.all((0.0 <= res.information) & (res.information <= 1.0))
        infos[name] = res
    assert infos["stuck"].information[0, 0] < 0.05
    assert infos["near"].information[0, 0] > 0.2
    assert infos["near"].nis[0] < 18.5  # chi-square, 4 degrees of freedom: its 99.9 % quantile


def test_an_update_beyond_its_sigma_points_is_relinearised_about_its_posterior_from_the_same_state():
    """Narrow points (alpha 0.3) and the prior far from the truth: the first updates pull the
    belief past the points' reach. Each relinearisation plays the posterior's sigma points from
    the batch's own state, warm-started from the batch's games by index; its update keeps the
    first one's trajectories and innovation statistics; none is due without the option, past
    its count, or for a posterior within reach."""
    from dataclasses import replace as _replace
    from lucidgames.services.estimation.ukf import beyond_reach

    sc = make_scenario("merging", 2, 4)
    opts = EstimatorOptions(ukf=_replace(EstimatorOptions().ukf, alpha=0.3), sigma_box=True, relinearizations=1)
    est, plain = Estimator(sc.spec, sc.theta[0], opts), Estimator(sc.spec, sc.theta[0], _replace(opts, relinearizations=0))
    belief, x, rng = est.space.prior(), sc.x0.copy(), np.random.default_rng(0)
    relinearised = 0
    for step in range(1, 6):
        x_next = dynamics.step(x, solve_game(GameProblem(sc.spec, x, sc.theta)).U[:, 0], sc.spec.dt) \
            + rng.normal(0, 0.01, size=x.shape)
        b = est.batch(belief, x, step)
        results = _solve_all(b.jobs)
        first = est.finish(b, results, x_next)
        assert plain.relinearized(b, first, results, 1) is None and est.relinearized(b, first, results, 2) is None
        nb = est.relinearized(b, first, results, 1)
        assert (nb is not None) == beyond_reach(b.sigma, first.belief.mean)
        res = first
        if nb is not None:
            relinearised += 1
            assert [j.id for j in nb.jobs] == [f"s{step}-r1-{i}" for i in range(len(b.jobs))]
            np.testing.assert_allclose(nb.sigma.wm @ nb.sigma.points, first.belief.mean, atol=1e-9)
            for j, j0 in zip(nb.jobs, b.jobs):
                np.testing.assert_array_equal(j.problem.x0, x)
                r = results[j0.id] if results[j0.id].solved else results[b.jobs[0].id]
                np.testing.assert_array_equal(j.warm_start[0], r.X)
            res = est.finish_relinearized(b, nb, _solve_all(nb.jobs), x_next, None, first)
            assert res is not None and res.trajectories is first.trajectories and res.nis is first.nis
            assert not np.allclose(res.belief.mean, first.belief.mean)
            assert np.all(np.isfinite(res.belief.mean)) and np.all(np.linalg.eigvalsh(res.belief.cov) > 0)
        belief, x = res.belief, x_next
    assert relinearised >= 1
    with pytest.raises(ValueError, match="relinearizations"):
        EstimatorOptions(relinearizations=-1)
