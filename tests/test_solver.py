import dataclasses

import numpy as np
from scipy import sparse
import pytest
from scipy import optimize

from lucidgames.services.scene.scenarios import SCENARIOS, make_scenario
from tests import tolerances as tol
from lucidgames.workers import dynamics, layout, potential
from lucidgames.workers.certificates import best_response_gap, kkt_residual, player_cost
from lucidgames.protocol.game import Bounds, CostWeights, GameProblem, GameSpec, InvalidGame, KeepOut, Road
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.solver import Lockstep, initial_guess, solve_game, solve_games


def small_interacting_game() -> GameProblem:
    """Two cars 4 m apart laterally, well inside a 6.6 m proximity zone (eta 3: the
    penalty's kink stays away, which a root finder needs), on a road too wide for its edges
    to matter: no hard constraint is active at the equilibrium."""
    spec = GameSpec(radii=(1.1, 1.1), road=Road(y_base=-50.0, y_max=50.0), n_knots=8,
                    bounds=Bounds(yaw_rate_max=5.0), weights=CostWeights(eta=3.0))
    x0 = np.array([[0.0, 0.0, 0.0, 20.0], [1.0, 4.0, 0.0, 21.0]])
    theta = np.array([[22.0, 1.0, 1.5], [20.0, 3.0, 0.8]])
    return GameProblem(spec, x0, theta)


def test_potential_derivatives_match_finite_differences():
    sc = make_scenario("merging", 3, 3)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    L = layout.layout_of(pb)
    z = L.pack(*initial_guess(pb))
    rng = np.random.default_rng(0)
    z = z + 0.1 * rng.normal(size=z.size)
    lin = potential.linearise(pb, z, np.zeros(L.neq), np.zeros(L.nin), 1e-4, 0.0)
    A = L.A.matrix(lin.A_vals)
    e = 1e-6
    for _ in range(5):
        dz = rng.normal(size=z.size)
        p, m = potential.evaluate(pb, z + e * dz), potential.evaluate(pb, z - e * dz)
        assert abs((p.value - m.value) / (2 * e) - lin.grad @ dz) < 1e-5 * max(1, abs(lin.grad @ dz))
        np.testing.assert_allclose((p.c - m.c) / (2 * e), A[: L.neq] @ dz, atol=1e-6)
        np.testing.assert_allclose((p.g - m.g) / (2 * e), -(A[L.neq :] @ dz), atol=1e-6)


@pytest.mark.parametrize("scenario,keep_out,players", [("merging", False, 3), ("obstacle", False, 3),
                                                       ("overtaking", True, 3), ("overtaking", True, 1)])
def test_lagrangian_hessian_matches_finite_differences(scenario, keep_out, players):
    """The exact model's Hessian (rho = 0) times a direction equals the central difference
    of the Lagrangian gradient grad P + [Jc ; -G]^T [y ; mu], with multipliers on every
    row: dynamics, proximity penalty, collision disks, the road's curved edge and the
    robust planner's keep-out ellipses."""
    sc = make_scenario(scenario, 3, 3)
    ko = None
    rng = np.random.default_rng(1)
    if keep_out:
        X0, _ = initial_guess(GameProblem(sc.spec, sc.x0, sc.theta))
        centers = X0[1:, 1:, :2] + rng.normal(size=X0[1:, 1:, :2].shape)  # around the agents
        if players == 1:  # the robot alone around predictions (the constant-velocity planner)
            sc = dataclasses.replace(sc, spec=dataclasses.replace(sc.spec, radii=sc.spec.radii[:1]),
                                     x0=sc.x0[:1], theta=sc.theta[:1])
        A = rng.normal(size=centers.shape[:2] + (2, 2))
        shapes = 0.1 * np.einsum("ktij,ktlj->ktil", A, A) + 0.05 * np.eye(2)  # positive definite
        ko = KeepOut(0, centers, shapes)
    pb = GameProblem(sc.spec, sc.x0, sc.theta, ko)
    L = layout.layout_of(pb)
    X, U = initial_guess(pb)
    X = X.copy()
    X[:, 1:, 1] += 0.3 * rng.normal(size=X[:, 1:, 1].shape)  # off the lane centres
    z = L.pack(X, U) + 0.01 * rng.normal(size=L.nz)
    y, mu = rng.normal(size=L.neq), rng.uniform(0.0, 2.0, size=L.nin)
    lin = potential.linearise(pb, z, y, mu, 1e-4, 0.0)
    assert np.any(pb.spec.road.lower(X[:, 1:, 0], curvature=True)[2] != 0) or not pb.spec.road.steps
    Hu = sparse.csc_matrix((lin.H_exact, L.HJ.indices, L.HJ.indptr), shape=L.HJ.shape)
    H = Hu + sparse.triu(Hu, 1).T

    def grad_lagrangian(zz):
        li = potential.linearise(pb, zz, y, mu, 1e-4, 0.0)
        return li.grad + li.transpose_times(np.concatenate([y, mu]))

    e = 1e-6
    for _ in range(3):
        dz = rng.normal(size=L.nz)
        fd = (grad_lagrangian(z + e * dz) - grad_lagrangian(z - e * dz)) / (2 * e)
        np.testing.assert_allclose(H @ dz, fd, atol=tol.FD_HESSIAN * max(1.0, np.max(np.abs(fd))))


def test_damped_curvature_model_drops_only_concave_pair_and_keep_out_terms():
    """H_damped(0) is H_exact less the pair terms' tangential curvature and the keep-out
    rows' curvature, all concave: on a straight road (no curved edge) H_exact - H_damped(0)
    is negative semidefinite, and non-zero when pairs are close and multipliers are on;
    H_damped(k) goes linearly from one to the other."""
    sc = make_scenario("overtaking", 3, 3)
    rng = np.random.default_rng(2)
    X0, _ = initial_guess(GameProblem(sc.spec, sc.x0, sc.theta))
    centers = X0[1:, 1:, :2] + rng.normal(size=X0[1:, 1:, :2].shape)
    A = rng.normal(size=centers.shape[:2] + (2, 2))
    ko = KeepOut(0, centers, 0.1 * np.einsum("ktij,ktlj->ktil", A, A) + 0.05 * np.eye(2))
    pb = GameProblem(sc.spec, sc.x0, sc.theta, ko)
    assert not pb.spec.road.steps
    L = layout.layout_of(pb)
    X, U = initial_guess(pb)
    z = L.pack(X, U) + 0.01 * rng.normal(size=L.nz)
    lin = potential.linearise(pb, z, rng.normal(size=L.neq), rng.uniform(0.0, 2.0, size=L.nin), 1e-4, 1e3)

    def full(data):
        Hu = sparse.csc_matrix((data, L.HJ.indices, L.HJ.indptr), shape=L.HJ.shape)
        return (Hu + sparse.triu(Hu, 1).T).toarray()

    diff = full(lin.H_exact) - full(lin.H_damped(0.0))
    np.testing.assert_array_equal(lin.H_damped(1.0), lin.H_exact)
    np.testing.assert_allclose(full(lin.H_exact) - full(lin.H_damped(0.25)), 0.75 * diff, atol=1e-9)
    eig = np.linalg.eigvalsh(diff)
    assert eig[0] < -1e-3, "nothing was dropped: the case is not exercised"
    assert eig[-1] <= 1e-9 * max(1.0, -eig[0])
    # where no pair term or keep-out row reaches, the two models agree entry by entry
    touched = np.zeros(L.nz, bool)
    touched[L.ix[:, :, 0:2].ravel()] = True
    np.testing.assert_array_equal(diff[~touched][:, ~touched], 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("keep", [0.0, 0.5])
def test_damped_curvature_model_reaches_the_same_equilibrium(keep):
    sc = make_scenario("overtaking", 3, 0)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    exact = solve_game(pb)
    partial = solve_game(pb, options=SolverOptions(pair_curvature=keep, max_iterations=200, certify=True))
    assert exact.solved and partial.solved
    assert np.max(partial.kkt_residual) <= 1e-4 and np.max(partial.best_response_gap) <= 1e-3
    np.testing.assert_allclose(partial.X, exact.X, atol=1e-3)  # [m], [rad], [m/s]: both at tolerance 1e-5


@pytest.mark.slow
def test_unconstrained_equilibrium_equals_stacked_stationarity_root():
    pb = small_interacting_game()
    sol = solve_game(pb, options=SolverOptions(tol_stationarity=1e-9))
    assert sol.solved
    L = layout.layout_of(pb)
    ev = potential.evaluate(pb, L.pack(sol.X, sol.U))
    assert np.min(ev.g) > 1e-3, "the test game must have no active inequality"
    gaps = np.linalg.norm(sol.X[0, 1:, :2] - sol.X[1, 1:, :2], axis=-1)
    assert np.any(gaps < pb.spec.weights.eta * 2.2), "the proximity penalty must be active"

    M, K, dt = 2, pb.spec.n_knots - 1, pb.spec.dt

    def costs(Uflat):
        U = Uflat.reshape(M, K, 2)
        return dynamics.rollout(pb.x0, U, dt), U

    def stacked(Uflat):  # every player's gradient of its own cost w.r.t. its own controls
        out = np.empty_like(Uflat)
        e = 1e-6
        for i in range(Uflat.size):
            v = i // (2 * K)
            p, m = Uflat.copy(), Uflat.copy()
            p[i] += e; m[i] -= e
            out[i] = (player_cost(pb, *costs(p), v) - player_cost(pb, *costs(m), v)) / (2 * e)
        return out

    root = optimize.root(stacked, np.zeros(M * K * 2), method="hybr", options={"xtol": 1e-12})
    assert np.max(np.abs(stacked(root.x))) < 1e-6
    np.testing.assert_allclose(root.x.reshape(M, K, 2), sol.U, atol=tol.STACKED_ROOT)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("players", [2, 3, 4])
def test_scenarios_seed0_certified(scenario, players):
    sc = make_scenario(scenario, players, 0)
    sol = solve_game(GameProblem(sc.spec, sc.x0, sc.theta), options=SolverOptions(certify=True))
    assert sol.solved, sol.status
    assert np.all(sol.kkt_residual <= tol.KKT), sol.kkt_residual
    assert np.all(sol.best_response_gap <= tol.BEST_RESPONSE), sol.best_response_gap
    assert sol.min_clearance_m >= tol.CLEARANCE
    assert sol.max_violation <= tol.VIOLATION
    # the trajectories obey the dynamics exactly as rolled out from the controls
    np.testing.assert_allclose(dynamics.rollout(sc.x0, sol.U, sc.spec.dt), sol.X, atol=1e-6)


@pytest.mark.slow
def test_certificates_reject_a_non_equilibrium():
    sc = make_scenario("merging", 3, 0)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    sol = solve_game(pb)
    U = sol.U.copy()
    U[1, :, 1] += 0.3  # player 1 accelerates more than it wants
    bad = dataclasses.replace(sol, U=U, X=dynamics.rollout(sc.x0, U, sc.spec.dt))
    assert kkt_residual(pb, bad, 1) > 100 * tol.KKT
    assert best_response_gap(pb, bad, 1) > 10 * tol.BEST_RESPONSE
    # players whose own controls did not change are still not in equilibrium with the others?
    # (their residual may be small or not); player 1's must be large, checked above.


def test_warm_start_reaches_same_equilibrium_in_fewer_iterations():
    # an instance with one equilibrium near both starts: on seeds 0 and 2 a cold start finds
    # another equilibrium (both certified), which is a property of the game, not of warm starts
    sc = make_scenario("overtaking", 3, 1)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    tight = SolverOptions(tol_stationarity=1e-8)  # so that "the same" is decided by the game, not the tolerance
    first = solve_game(pb, options=tight)
    X, U = dynamics.shift_plan(first.X, first.U, sc.spec.dt)
    nxt = GameProblem(sc.spec, X[:, 0], sc.theta)
    cold = solve_game(nxt, options=tight)
    warm = solve_game(nxt, (X, U), tight)
    assert cold.solved and warm.solved
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.X, cold.X, atol=tol.SAME_EQUILIBRIUM)


@pytest.mark.slow
@pytest.mark.parametrize("scenario,seed", [("merging", 1), ("overtaking", 2)])
def test_full_steps_taken_on_the_kkt_residual_change_the_path_not_the_equilibrium(scenario, seed):
    """Full exact steps accepted because they cut the KKT residual (not the merit) must
    still end at the equilibrium the merit-only line search finds, with the certificates."""
    sc = make_scenario(scenario, 3, seed)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    tight = SolverOptions(tol_stationarity=1e-8)
    first = solve_game(pb, options=tight)
    X, U = dynamics.shift_plan(first.X, first.U, sc.spec.dt)
    nxt = GameProblem(sc.spec, X[:, 0], sc.theta)
    local = solve_game(nxt, (X, U), SolverOptions(tol_stationarity=1e-8, certify=True))
    merit_only = solve_game(nxt, (X, U), SolverOptions(tol_stationarity=1e-8, local_acceptance=1.0))
    assert local.solved and merit_only.solved
    np.testing.assert_allclose(local.X, merit_only.X, atol=tol.SAME_EQUILIBRIUM)
    assert np.all(local.kkt_residual <= tol.KKT) and np.all(local.best_response_gap <= tol.BEST_RESPONSE)


def test_invalid_parameters_are_refused_with_a_named_field():
    sc = make_scenario("merging", 2, 0)
    th = sc.theta.copy()
    th[1, 2] = 0.0
    with pytest.raises(InvalidGame, match="aggressiveness"):
        GameProblem(sc.spec, sc.x0, th)
    th = sc.theta.copy()
    th[0, 0] = np.nan
    with pytest.raises(InvalidGame, match="theta"):
        GameProblem(sc.spec, sc.x0, th)
    with pytest.raises(InvalidGame, match=r"x0: shape \(3, 4\)"):
        GameProblem(sc.spec, np.zeros((3, 4)), sc.theta)
    with pytest.raises(InvalidGame, match="warm|X"):
        solve_game(GameProblem(sc.spec, sc.x0, sc.theta), (np.zeros((2, 5, 4)), np.zeros((2, 4, 2))))
    with pytest.raises(ValueError, match="max_iteratons"):
        SolverOptions.from_mapping({"max_iteratons": 3})
    with pytest.raises(ValueError, match="tol_stationarity"):
        SolverOptions(tol_stationarity=-1.0)


def test_non_convergence_is_a_status_not_an_exception():
    sc = make_scenario("overtaking", 3, 0)
    sol = solve_game(GameProblem(sc.spec, sc.x0, sc.theta), options=SolverOptions(max_iterations=1))
    assert sol.status.value == "max_iterations"
    assert np.all(np.isfinite(sol.X))


def test_qp_subproblem_matches_cvxpy():
    """The first SQP step from Clarabel's direct sparse API equals the same QP modelled in cvxpy."""
    import cvxpy as cp
    from scipy import sparse

    from lucidgames.workers.qp import QP

    sc = make_scenario("obstacle", 2, 0)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    L = layout.layout_of(pb)
    z = L.pack(*initial_guess(pb))
    lin = potential.linearise(pb, z, np.zeros(L.neq), np.zeros(L.nin), 1e-4, 1e3)
    sol = QP(L, L.H, SolverOptions()).solve(lin.H_convex, lin.grad, lin.A_vals, np.concatenate([-lin.c, lin.g]))
    P = sparse.csc_matrix((lin.H_convex, L.H.indices, L.H.indptr), shape=L.H.shape)
    P = (P + sparse.triu(P, 1).T).toarray()
    A = L.A.matrix(lin.A_vals)
    d = cp.Variable(L.nz)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(d, cp.psd_wrap(P)) + lin.grad @ d),
                      [A[: L.neq] @ d == -lin.c, A[L.neq :] @ d <= lin.g])
    prob.solve(solver=cp.SCS, eps=1e-9, max_iters=200000)
    assert prob.status == "optimal"
    np.testing.assert_allclose(np.asarray(sol.x), d.value, atol=1e-3)
    # the rows are rescaled for Clarabel: its multipliers must come back in the QP's units
    lam = prob.constraints[1].dual_value
    np.testing.assert_allclose(sol.z[L.neq:], lam, atol=1e-3 * max(1.0, np.max(np.abs(lam))))


def test_every_reused_qp_answers_as_a_fresh_workspace(monkeypatch):
    """Every QP a reused Clarabel workspace solves, failures included, gets the answer a
    fresh workspace gives. (A solver that failed once, then updated with the next QP, was
    seen failing on every later one; merging seed 5 has such a failure of the exact model.)"""
    from lucidgames.workers import qp

    real = qp.QP.solve
    checked, statuses, tolerances = [], [], []

    def compare(self, H, q, A, b):
        reused = self.solver is not None
        tolerances.append(self.tolerance)
        out = real(self, H, q, A, b)
        statuses.append(out.status)
        if reused:
            new = qp.QP(self.L, self.pattern, SolverOptions())
            new.set_tolerance(self.tolerance)  # the adaptive tolerance this QP was given
            fresh = real(new, H, q, A, b)
            # a failed QP's iterate means nothing; a solved one must be bit-identical
            same = out.status == fresh.status and (not out.ok or np.array_equal(out.x, fresh.x))
            checked.append((same, out.status, fresh.status))
        return out

    monkeypatch.setattr(qp.QP, "solve", compare)
    sc = make_scenario("merging", 3, 0)
    clarabel_only = SolverOptions(qp_active_set_tries=0)  # every QP to a Clarabel workspace
    cold = solve_game(GameProblem(sc.spec, sc.x0, sc.theta), options=clarabel_only)
    X, U = dynamics.shift_plan(cold.X, cold.U, sc.spec.dt)
    solve_game(GameProblem(sc.spec, X[:, 0], sc.theta), (X, U), clarabel_only)
    assert any(status not in ("Solved", "AlmostSolved") for status in statuses), "no QP failed: the case is not exercised"
    assert len(set(tolerances)) > 1, "the QP tolerance never changed: settings updates are not exercised"
    assert checked and all(c[0] for c in checked), [c for c in checked if not c[0]]


def test_reused_qp_workspaces_change_no_result():
    """Workers keep QP workspaces per problem shape; a solve must not depend on history."""
    from lucidgames.workers import qp

    a, b = make_scenario("merging", 3, 0), make_scenario("merging", 3, 7)
    pa, pb = GameProblem(a.spec, a.x0, a.theta), GameProblem(b.spec, b.x0, b.theta)
    qp._LOCAL.__dict__.clear()  # this thread's workspaces
    fresh = solve_game(pb)
    solve_game(pa)
    again = solve_game(pb)
    assert fresh.iterations == again.iterations
    np.testing.assert_array_equal(fresh.X, again.X)
    np.testing.assert_array_equal(fresh.U, again.U)


def test_inconsistent_linearisation_takes_an_elastic_step(monkeypatch):
    """Two cars overlapping side by side cannot part within one step: the linearised
    collision constraint at the first knot is infeasible. The solver must still return a
    finite plan that separates them as fast as the bounds allow, not fail (with the default
    recovery_knots = 0: the relaxation of a start inside a constraint would make it feasible)."""
    spec = GameSpec(radii=(1.1, 1.1), road=Road(y_base=-20.0, y_max=20.0))
    x0 = np.array([[0.0, 0.0, 0.0, 20.0], [0.0, 1.6, 0.0, 20.0]])  # 0.6 m of overlap
    theta = np.array([[20.0, 0.0, 1.0], [20.0, 1.6, 1.0]])
    from lucidgames.workers import qp

    calls = []
    real = qp.ElasticQP.solve_elastic
    monkeypatch.setattr(qp.ElasticQP, "solve_elastic", lambda self, *a: calls.append(1) or real(self, *a))
    sol = solve_game(GameProblem(spec, x0, theta))
    assert calls, "the plain QP was feasible: this test does not reach elastic mode"
    assert sol.status.value != "qp_failed"
    assert np.all(np.isfinite(sol.X))
    gaps = np.linalg.norm(sol.X[0, :, :2] - sol.X[1, :, :2], axis=-1) - 2.2
    assert gaps[0] < 0 and gaps[-1] >= -1e-6  # overlapping at first, apart by the end


@pytest.mark.slow
def test_a_start_inside_another_car_is_relaxed_then_recovered():
    """Two cars stopped side by side 5 cm inside each other (noise on a measured standstill)
    cannot part within a knot. With the exact constraints the SQP fails; with the
    relaxation the problem is solved and certified, the overlap never grows past the
    initial one, and from `recovery_knots` on the cars are apart."""
    x0 = np.array([[0.0, 1.8, 0.0, 0.0], [0.3, 1.8 + np.sqrt(2.15**2 - 0.3**2), 0.0, 0.0]])  # 5 cm of overlap
    theta = np.array([[12.0, 1.8, 1.0], [12.0, 5.4, 1.0]])
    road = Road(y_base=0.0, y_max=7.2)
    exact = solve_game(GameProblem(GameSpec(radii=(1.1, 1.1), road=road, recovery_knots=0), x0, theta))
    assert not exact.solved
    spec = GameSpec(radii=(1.1, 1.1), road=road, recovery_knots=10)
    pb = GameProblem(spec, x0, theta)
    allow = pb.relaxation[0][0]
    assert allow[0] == pytest.approx(0.05, abs=1e-9) and allow[spec.recovery_knots - 1:].max() == 0.0
    assert not pb.relaxation[1].any() and not pb.relaxation[2].any()  # inside the road: nothing relaxed
    assert GameProblem(spec, x0 + np.array([[0.0, -0.05, 0.0, 0.0], [0.0, 0.05, 0.0, 0.0]]), theta).relaxation is None
    sol = solve_game(pb, options=SolverOptions(certify=True))
    assert sol.solved
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)
    gaps = np.linalg.norm(sol.X[0, 1:, :2] - sol.X[1, 1:, :2], axis=-1) - 2.2
    assert np.all(gaps >= -allow + tol.CLEARANCE)
    assert np.all(gaps[spec.recovery_knots - 1:] >= tol.CLEARANCE)
    assert sol.min_clearance_m == pytest.approx(gaps.min(), abs=1e-9)  # the true clearance, not the relaxed row


@pytest.mark.slow
def test_a_car_heading_off_the_road_faster_than_it_can_turn_back_is_relaxed_and_solved():
    """A recorded car changing lanes at 28.8 m/s, heading 0.22 rad down toward the edge 0.99 m
    below its disk. Turning back at the yaw-rate bound (0.5 rad/s), simulated with the game's
    own dynamics, takes it 1.39 m down: no control keeps it on the road, and with the exact
    constraints no game from that state converges. The allowance is that arc's overshoot; with
    it the game is solved and certified, and the car is back on the road from `recovery_knots`."""
    from lucidgames.workers import dynamics

    road = Road(y_base=-3.5, y_max=10.5)
    x0 = np.array([[980.0, 5.25, 0.0, 27.6], [1003.8, -3.5 + 1.2 + 0.99, -0.22, 28.8]])
    theta = np.array([[27.6, 5.25, 1.0], [28.8, -1.75, 1.0]])
    x, lowest = x0[1].copy(), x0[1, 1]
    for _ in range(100):  # the yaw-rate bound back to the road's heading, 10 ms steps
        x = dynamics.step(x, np.array([min(0.5, -x[2] / 0.01), 0.0]), 0.01)
        lowest = min(lowest, x[1])
    overshoot = x0[1, 1] - lowest
    assert overshoot == pytest.approx(1.39, abs=0.01) and overshoot > 0.99
    exact = solve_game(GameProblem(GameSpec(radii=(1.2, 1.2), road=road, recovery_knots=0), x0, theta))
    assert not exact.solved
    spec = GameSpec(radii=(1.2, 1.2), road=road, recovery_knots=10)
    pb = GameProblem(spec, x0, theta)
    lower = pb.relaxation[2]
    assert lower[1, 0] == pytest.approx(overshoot - 0.99, abs=0.01) and not lower[0].any()
    assert not pb.relaxation[0].any() and not pb.relaxation[1].any()
    sol = solve_game(pb, options=SolverOptions(certify=True))
    assert sol.solved
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)
    edge = sol.X[1, 1:, 1] - 1.2 - (-3.5)
    assert np.all(edge >= -lower[1] + tol.CLEARANCE) and np.all(edge[spec.recovery_knots - 1:] >= tol.CLEARANCE)


def test_a_car_behind_a_rising_taper_is_relaxed_by_its_heading_to_the_edge_and_solved():
    """The merging road's acceleration lane tapers up (its lower edge rises 0.07 m per metre
    here). A ramp car tracked from noisy positions starts 0.17 m below that edge's constraint,
    heading 0.02 rad up: more slowly than the edge rises, so it is heading into it. No game from
    that state converges with the exact constraints. Its allowance is the start's violation and
    the overshoot of turning to the edge's direction at the yaw-rate bound, simulated here in
    the edge's frame with the game's own dynamics; with it the game is solved and certified."""
    sc = make_scenario("merging", 3, 1)
    x0 = np.array([[57.88, 3.91, -0.03, 28.96], [55.18, -2.094, 0.021, 23.35], [42.39, 5.38, 0.0, 24.15]])
    low, slope = sc.spec.road.lower(x0[1:2, 0])
    below = float(low[0] + sc.spec.radii[1] - x0[1, 1])
    assert 0.15 < below < 0.2 and x0[1, 2] < np.arctan(slope[0])
    exact = solve_game(GameProblem(dataclasses.replace(sc.spec, recovery_knots=0), x0, sc.theta))
    assert not exact.solved
    x, lowest = np.array([0.0, 0.0, x0[1, 2] - np.arctan(slope[0]), x0[1, 3]]), 0.0
    for _ in range(100):  # toward the edge's direction at the yaw-rate bound, 10 ms steps
        x = dynamics.step(x, np.array([min(0.5, -x[2] / 0.01), 0.0]), 0.01)
        lowest = min(lowest, x[1])
    spec = dataclasses.replace(sc.spec, recovery_knots=10)
    pb = GameProblem(spec, x0, sc.theta)
    lower = pb.relaxation[2]
    assert lower[1, 0] == pytest.approx(below - lowest, abs=0.005) and not lower[0].any() and not lower[2].any()
    sol = solve_game(pb, options=SolverOptions(certify=True))
    assert sol.solved
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)


def test_recovery_knots_must_be_a_non_negative_integer():
    for bad in (-1, 2.5, True):
        with pytest.raises(InvalidGame, match="recovery_knots"):
            GameSpec(radii=(1.1,), road=Road(y_base=0.0, y_max=7.2), recovery_knots=bad)


@pytest.mark.slow
def test_a_players_own_lane_weight_is_the_game_its_certificates_check():
    """lane_weights scales one player's lateral tracking in the potential; the certificates
    code each player's cost apart, so a solved game with a firmer robot must still be an
    equilibrium of the game whose robot holds its lane that firmly, and the robot ends
    nearer its lane than with the shared weight."""
    sc = make_scenario("merging", 3, 0)
    firm = dataclasses.replace(sc.spec, lane_weights=(10.0, 1.0, 1.0))
    sol = solve_game(GameProblem(firm, sc.x0, sc.theta), options=SolverOptions(certify=True))
    assert sol.solved
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)
    shared = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    off = lambda s: np.abs(s.X[0, 1:, 1] - sc.theta[0, 1]).sum()  # noqa: E731
    assert off(sol) < off(shared)


@pytest.mark.slow
def test_a_road_margin_keeps_a_players_disk_that_far_from_the_edges_and_nothing_else_changes_for_it():
    """A robot that wants a lane past the road's upper edge presses its disk against it. With a
    road margin m it stays m further in, certified; alone on the road that is the game of a disk
    m larger (an independent spec of the same constraints), and the collisions keep the radii."""
    sc = make_scenario("overtaking", 3, 0)
    theta = sc.theta.copy()
    theta[0, 1] = sc.spec.road.y_max + 1.0
    m, r = 0.3, sc.spec.radii[0]
    margin = dataclasses.replace(sc.spec, road_margins=(m, 0.0, 0.0))
    plain = solve_game(GameProblem(sc.spec, sc.x0, theta))
    kept = solve_game(GameProblem(margin, sc.x0, theta), options=SolverOptions(certify=True))
    assert plain.solved and kept.solved
    assert np.all(kept.kkt_residual <= tol.KKT) and np.all(kept.best_response_gap <= tol.BEST_RESPONSE)
    edge = lambda s: np.max(s.X[0, 1:, 1]) + r - sc.spec.road.y_max  # noqa: E731
    assert edge(plain) > -0.05 and edge(kept) <= -m + 1e-4
    alone = dataclasses.replace(sc.spec, radii=(r,), lane_weights=(), road_margins=(m,))
    grown = dataclasses.replace(alone, radii=(r + m,), road_margins=())
    a = solve_game(GameProblem(alone, sc.x0[:1], theta[:1]))
    g = solve_game(GameProblem(grown, sc.x0[:1], theta[:1]))
    np.testing.assert_allclose(a.X, g.X, atol=1e-6)
    for bad in ((0.2,), (0.2, -0.1, 0.0), (0.2, float("nan"), 0.0)):
        with pytest.raises(InvalidGame, match="road_margins"):
            dataclasses.replace(sc.spec, road_margins=bad)


def test_lane_weights_need_one_positive_factor_per_player():
    road = Road(y_base=0.0, y_max=7.2)
    for bad in ((1.0,), (1.0, 0.0), (1.0, float("nan"))):
        with pytest.raises(InvalidGame, match="lane_weights"):
            GameSpec(radii=(1.1, 1.1), road=road, lane_weights=bad)


@pytest.mark.slow
def test_a_far_warm_start_does_not_cycle_between_the_two_acceptance_tests():
    """Merging, 2 players: the equilibrium for the prior's belief, as a warm start for a
    driver who wants 11.3 m/s instead of 20. Judged against the current residual, the
    KKT test took a step that raised the merit and the merit test the step back, forever
    (20 iterations, unsolved); against the best residual so far it converges."""
    from lucidgames.services.coordinator.core import LOOP_SOLVER

    sc = make_scenario("merging", 2, 0)
    prior = np.array([sc.theta[0], [20.0, 3.6, 1.5]])
    start = solve_game(GameProblem(sc.spec, sc.x0, prior), options=LOOP_SOLVER)
    assert start.solved
    theta = np.array([sc.theta[0], [11.34, 3.6, 1.5]])
    pb = GameProblem(sc.spec, sc.x0, theta)
    warm = solve_game(pb, (start.X, start.U), LOOP_SOLVER, (start.dual_dynamics, start.dual_inequality))
    assert warm.solved and warm.iterations <= 8, (warm.status, warm.iterations)
    # the same equilibrium as from a cold start, both solved tightly, and certified
    tight = dataclasses.replace(LOOP_SOLVER, tol_stationarity=1e-8, tol_feasibility=1e-8, tol_complementarity=1e-8,
                                max_iterations=100, qp_tolerance=1e-8, certify=True)
    a = solve_game(pb, (warm.X, warm.U), tight, (warm.dual_dynamics, warm.dual_inequality))
    b = solve_game(pb, options=tight)
    assert a.solved and b.solved
    np.testing.assert_allclose(a.X, b.X, atol=tol.SAME_EQUILIBRIUM)
    assert np.all(a.kkt_residual <= tol.KKT) and np.all(a.best_response_gap <= tol.BEST_RESPONSE)


def test_a_solve_stops_at_its_time_limit_with_a_status():
    """A cold 4-player overtaking game needs tens of iterations; with a budget far below one
    iteration it stops before the first, with status time_limit and its start finite."""
    from lucidgames.protocol.solution import SolveStatus

    sc = make_scenario("overtaking", 4, 2)
    full = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    cut = solve_game(GameProblem(sc.spec, sc.x0, sc.theta), options=SolverOptions(time_limit_s=1e-9))
    assert full.iterations > 1 and full.solved
    assert cut.status is SolveStatus.TIME_LIMIT and cut.iterations == 0
    assert np.all(np.isfinite(cut.X)) and np.all(np.isfinite(cut.U))


def _lateral(sc, kappa):
    return dataclasses.replace(sc.spec, weights=dataclasses.replace(sc.spec.weights, lateral_scale=kappa))


@pytest.mark.parametrize("kappa", [2.5, 6.0])
def test_the_lateral_scale_derivatives_match_finite_differences(kappa):
    """With the penalty's distance sqrt(dx^2 + (kappa dy)^2), the gradient, and the exact
    Hessian of the Lagrangian with multipliers on every row, against central differences."""
    sc = make_scenario("merging", 3, 3)
    pb = GameProblem(_lateral(sc, kappa), sc.x0, sc.theta)
    L = layout.layout_of(pb)
    rng = np.random.default_rng(3)
    X, U = initial_guess(pb)
    X = X.copy()
    X[:, 1:, 1] += 0.3 * rng.normal(size=X[:, 1:, 1].shape)
    z = L.pack(X, U) + 0.01 * rng.normal(size=L.nz)
    y, mu = rng.normal(size=L.neq), rng.uniform(0.0, 2.0, size=L.nin)
    lin = potential.linearise(pb, z, y, mu, 1e-4, 0.0)
    assert np.any(lin.grad != potential.linearise(GameProblem(sc.spec, sc.x0, sc.theta), z, y, mu, 1e-4, 0.0).grad)
    e = 1e-6
    Hu = sparse.csc_matrix((lin.H_exact, L.HJ.indices, L.HJ.indptr), shape=L.HJ.shape)
    H = Hu + sparse.triu(Hu, 1).T

    def grad_lagrangian(zz):
        li = potential.linearise(pb, zz, y, mu, 1e-4, 0.0)
        return li.grad + li.transpose_times(np.concatenate([y, mu]))

    for _ in range(3):
        dz = rng.normal(size=L.nz)
        p, m = potential.evaluate(pb, z + e * dz), potential.evaluate(pb, z - e * dz)
        assert abs((p.value - m.value) / (2 * e) - lin.grad @ dz) < 1e-5 * max(1, abs(lin.grad @ dz))
        fd = (grad_lagrangian(z + e * dz) - grad_lagrangian(z - e * dz)) / (2 * e)
        np.testing.assert_allclose(H @ dz, fd, atol=tol.FD_HESSIAN * max(1.0, np.max(np.abs(fd))))


@pytest.mark.parametrize("kappa", [2.0, 6.0])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_with_a_lateral_scale_the_paper_scenarios_equilibria_are_certified(scenario, kappa):
    """The model change keeps what the solver is paid for: each of the paper's scenarios, with
    the penalty's lateral scale at 2 or 6, solves to an equilibrium every player's own KKT
    residual and best response certify (coded apart from the potential, in
    certificates.player_cost); and a scale of 1 is the paper's game, to the last bit."""
    sc = make_scenario(scenario, 3, 0)
    sol = solve_game(GameProblem(_lateral(sc, kappa), sc.x0, sc.theta), options=SolverOptions(certify=True))
    assert sol.solved, sol.status
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)
    assert sol.min_clearance_m >= tol.CLEARANCE
    one = solve_game(GameProblem(_lateral(sc, 1.0), sc.x0, sc.theta))
    paper = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    np.testing.assert_array_equal(one.X, paper.X)


def test_a_car_alongside_in_the_next_lane_is_no_conflict_with_a_lateral_scale():
    """Two cars side by side 3.5 m apart, both at their desired speed in their own lanes: the
    paper's isotropic zone (6.6 m) has them push apart; with a lateral scale of 2 (3.5 m aside
    counts as 7 m) neither moves off its lane."""
    spec = GameSpec(radii=(1.1, 1.1), road=Road(y_base=0.0, y_max=10.5), n_knots=21)
    x0 = np.array([[0.0, 1.75, 0.0, 25.0], [0.0, 5.25, 0.0, 25.0]])
    theta = np.array([[25.0, 1.75, 1.0], [25.0, 5.25, 1.0]])
    iso = solve_game(GameProblem(spec, x0, theta))
    aniso = solve_game(GameProblem(dataclasses.replace(spec, weights=CostWeights(lateral_scale=2.0)), x0, theta))
    assert iso.solved and aniso.solved
    drift = lambda s: np.max(np.abs(s.X[:, :, 1] - x0[:, None, 1]))  # noqa: E731
    assert drift(iso) > 0.1 and drift(aniso) < 1e-6


def test_a_sublane_driver_alongside_is_pushed_at_a_lateral_scale_of_2_and_not_at_6():
    """1.2 m disks (a 7.2 m zone) on 3.5 m lanes, one car 0.3 m off its lane's centre toward the
    other, each wanting to stay where it is: at a scale of 2 the zone still reaches 3.6 m across
    and the pair drifts apart; at 6 (1.2 m across) neither moves."""
    spec = GameSpec(radii=(1.2, 1.2), road=Road(y_base=0.0, y_max=10.5), n_knots=21)
    x0 = np.array([[0.0, 1.75, 0.0, 25.0], [0.0, 4.95, 0.0, 25.0]])
    theta = np.array([[25.0, 1.75, 1.0], [25.0, 4.95, 1.0]])
    sols = {k: solve_game(GameProblem(dataclasses.replace(spec, weights=CostWeights(lateral_scale=k)), x0, theta))
            for k in (2.0, 6.0)}
    assert all(s.solved for s in sols.values())
    drift = {k: np.max(np.abs(s.X[:, :, 1] - x0[:, None, 1])) for k, s in sols.items()}
    assert drift[2.0] > 0.01 and drift[6.0] < 1e-6


def _mixed_games():
    """Games of several shapes and kinds, as one request may carry them: cold and warm
    starts of one scenario at other parameters, a 3-player ramp game, keep-out ellipses on
    the robot, a start inside another car (relaxed rows) and a game with other options."""
    rng = np.random.default_rng(4)
    sc = make_scenario("merging", 2, 1)
    first = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    X, U = dynamics.shift_plan(first.X, first.U, sc.spec.dt)
    duals = layout.shift_duals(first.dual_dynamics, first.dual_inequality, sc.spec.n_knots)
    games = []
    for k in range(4):
        th = sc.theta + rng.normal(0.0, 0.3, sc.theta.shape) * [1.0, 0.3, 0.05]
        games.append((GameProblem(sc.spec, X[:, 0], th), None if k == 0 else (X, U), SolverOptions(),
                      None if k < 2 else duals))
    ramp = make_scenario("merging", 3, 2)
    games.append((GameProblem(ramp.spec, ramp.x0, ramp.theta), None, SolverOptions(), None))
    ov = make_scenario("overtaking", 2, 0)
    X0, _ = initial_guess(GameProblem(ov.spec, ov.x0, ov.theta))
    ko = KeepOut(0, X0[1:, 1:, :2] + [[4.0, 0.5]], np.broadcast_to(np.eye(2) / 4.0, (1, ov.spec.n_knots - 1, 2, 2)).copy())
    games.append((GameProblem(ov.spec, ov.x0, ov.theta, ko), None, SolverOptions(), None))
    x0 = np.array([[0.0, 1.8, 0.0, 0.0], [0.3, 1.8 + np.sqrt(2.15**2 - 0.3**2), 0.0, 0.0]])
    spec = GameSpec(radii=(1.1, 1.1), road=Road(y_base=0.0, y_max=7.2), recovery_knots=10)
    games.append((GameProblem(spec, x0, np.array([[12.0, 1.8, 1.0], [12.0, 5.4, 1.0]])), None, SolverOptions(), None))
    games.append((GameProblem(sc.spec, sc.x0, sc.theta), None, SolverOptions(max_iterations=2), None))
    return games


def test_games_solved_together_are_each_the_game_solved_alone():
    """Lock-step solving changes no result: every game's solution, multipliers, status and
    counts are bit-identical to its solve alone, whatever the other games of the call, and
    each game is reported once, as it ends."""
    games = _mixed_games()
    seen = []
    together = solve_games(*(list(a) for a in zip(*games)), on_solved=lambda i, s: seen.append((i, s)))
    assert sorted(i for i, _ in seen) == list(range(len(games)))
    assert all(together[i] is s for i, s in seen)
    assert together[-1].status.value == "max_iterations" and sum(s.solved for s in together) == len(games) - 1
    for (pb, ws, opts, wd), both in zip(games, together):
        alone = solve_game(pb, ws, opts, wd)
        assert (both.status, both.iterations, both.qp_iterations, both.active_set_steps) == \
            (alone.status, alone.iterations, alone.qp_iterations, alone.active_set_steps)
        for a, b in [(both.X, alone.X), (both.U, alone.U), (both.dual_dynamics, alone.dual_dynamics),
                     (both.dual_inequality, alone.dual_inequality)]:
            np.testing.assert_array_equal(a, b)
        assert both.potential == alone.potential and both.stationarity == alone.stationarity


def test_a_game_solved_together_reports_the_time_its_answer_took():
    """A game's solve time in a `Lockstep` is the wall time from when it was added to its
    end, the other games' rounds in between included."""
    import time

    games = _mixed_games()
    pool, ends = Lockstep(), []
    t0 = time.perf_counter()
    for pb, ws, opts, wd in games:
        pool.add(pb, ws, opts, wd, lambda sol: ends.append((time.perf_counter(), sol)))
    t1 = time.perf_counter()
    rounds = []  # when each round started
    while pool:
        rounds.append(time.perf_counter())
        pool.round()
    assert len(ends) == len(games) and len(pool) == 0
    for t, sol in ends:
        # it ended in the last round that started before its report
        assert max(r for r in rounds if r < t) - t1 <= sol.solve_time_s <= t - t0


def test_games_linearised_together_are_each_linearised_alone():
    """`linearise_many` over stacked games (a ramp's curved edge, a lateral scale, keep-out
    ellipses) gives each game exactly what `linearise` gives it alone, Hessian models too."""
    rng = np.random.default_rng(2)
    sc = make_scenario("merging", 3, 3)
    spec = dataclasses.replace(sc.spec, weights=dataclasses.replace(sc.spec.weights, lateral_scale=2.0))
    X0, _ = initial_guess(GameProblem(spec, sc.x0, sc.theta))
    pbs = []
    for _ in range(3):
        ko = KeepOut(0, X0[1:2, 1:, :2] + rng.normal(size=(1, spec.n_knots - 1, 2)),
                     np.broadcast_to(np.eye(2) / 3.0, (1, spec.n_knots - 1, 2, 2)).copy())
        pbs.append(GameProblem(spec, sc.x0 + rng.normal(0.0, 0.2, sc.x0.shape), sc.theta * rng.uniform(0.9, 1.1, (3, 3)), ko))
    L = layout.layout_of(pbs[0])
    Z = np.stack([L.pack(*initial_guess(p)) for p in pbs]) + 0.1 * rng.normal(size=(3, L.nz))
    Y, MU = rng.normal(size=(3, L.neq)), rng.uniform(0.0, 2.0, (3, L.nin))
    many = potential.linearise_many(pbs, Z, Y, MU, 1e-4, 1e3)
    for i, (pb, lin) in enumerate(zip(pbs, many)):
        one = potential.linearise(pb, Z[i], Y[i], MU[i], 1e-4, 1e3)
        assert lin.value == one.value
        for a, b in [(lin.grad, one.grad), (lin.c, one.c), (lin.g, one.g), (lin.A_vals, one.A_vals),
                     (lin.H_exact, one.H_exact), (lin.H_convex, one.H_convex), (lin.H_damped(0.3), one.H_damped(0.3))]:
            np.testing.assert_array_equal(a, b)
        ev = potential.evaluate_many(pbs, Z)[i]
        assert ev.value == potential.evaluate(pb, Z[i]).value
        np.testing.assert_array_equal(ev.g, one.g)


def test_games_that_differ_only_in_their_time_limits_are_linearised_together(monkeypatch):
    """A deadline gives each game a budget of its own: they still share each round's
    linearisation, and each stops at its own limit (a limit already spent ends a game at once,
    with its start and the status time_limit)."""
    import dataclasses as dc

    games = _mixed_games()[:4]
    passes = []
    original = potential.linearise_many
    monkeypatch.setattr(potential, "linearise_many", lambda pbs, *a: passes.append(len(pbs)) or original(pbs, *a))
    pool, out = Lockstep(), {}
    for k, (pb, ws, opts, wd) in enumerate(games):
        pool.add(pb, ws, dc.replace(opts, time_limit_s=1e-9 if k == 0 else 5.0 + k), wd,
                 lambda sol, k=k: out.__setitem__(k, sol))
    while pool:
        pool.round()
    assert passes[0] == 4  # the first models of all four in one pass
    assert out[0].status.value == "time_limit" and out[0].iterations == 0  # a cold start, spent
    for k in range(1, 4):
        alone = solve_game(*games[k])
        assert out[k].status == alone.status and np.array_equal(out[k].U, alone.U)


def test_with_a_limit_games_take_turns_in_the_order_they_came():
    """Lockstep(limit=2) on four games: at most two iterate in a round, the first two added
    end before the last two start, and every result is its solve alone."""
    games = _mixed_games()[:4]
    pool, order = Lockstep(limit=2), []
    for k, g in enumerate(games):
        pool.add(*g, lambda sol, k=k: order.append((k, sol)))
    rounds = 0
    while pool:
        pool.round()
        rounds += 1
    ks = [k for k, _ in order]
    assert sorted(ks) == [0, 1, 2, 3] and set(ks[:2]) == {0, 1}
    for k, sol in order:
        alone = solve_game(*games[k])
        assert sol.iterations == alone.iterations and np.array_equal(sol.X, alone.X)
    with pytest.raises(ValueError):
        Lockstep(limit=0)


def test_games_with_a_deadlines_budget_take_turns_one_at_a_time():
    """Lockstep(limit=4, budgeted_limit=1): games sent with a budget (a deadline's) iterate one
    at a time, in the order they came, while games without one share rounds."""
    import dataclasses as dc

    games = _mixed_games()[:3]
    pool, order = Lockstep(limit=4, budgeted_limit=1), []
    for k, (pb, ws, opts, wd) in enumerate(games):
        pool.add(pb, ws, dc.replace(opts, time_limit_s=5.0), wd, lambda sol, k=k: order.append(k))
    counts = []
    while pool:
        pool.round()
        counts.append(len(pool))
    assert order == [0, 1, 2]
    # one game at a time: each round ends at most one, and the pool shrinks one by one
    assert all(a - b in (0, 1) for a, b in zip([3] + counts, counts))


def test_two_threads_solving_at_once_get_the_single_thread_results():
    """The coordinator solves its plan on one thread while the batch solved ahead runs on another
    (and an in-process pool may solve from several): with equal options, games of one shape
    solved from two threads at once are each bit-identical to their solve on one thread. (With
    one Clarabel workspace per shape shared by the threads, they overwrote each other's data or
    raised "Already borrowed".)"""
    import threading

    problems = [GameProblem(sc.spec, sc.x0, sc.theta) for sc in (make_scenario("merging", 3, s) for s in range(6))]
    options = SolverOptions(qp_active_set_tries=0)  # every QP through a Clarabel workspace
    alone = [solve_game(p, options=options) for p in problems]
    out: dict = {}
    errors: list = []
    start = threading.Barrier(2)

    def solve_all(name, order):
        try:
            start.wait()
            out[name] = {i: solve_game(problems[i], options=options) for i in order}
        except BaseException as exc:  # reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=solve_all, args=("a", range(6))),
               threading.Thread(target=solve_all, args=("b", reversed(range(6))))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for name in ("a", "b"):
        for i, ref in enumerate(alone):
            got = out[name][i]
            assert got.status == ref.status and got.iterations == ref.iterations
            np.testing.assert_array_equal(got.X, ref.X)
            np.testing.assert_array_equal(got.U, ref.U)
