"""The QP solved on a predicted active set against the same QP solved by Clarabel."""

import numpy as np
import pytest

from lucidgames.services.scene.scenarios import make_scenario
from tests import tolerances as tol
from lucidgames.workers import dynamics, layout, potential
from lucidgames.workers.active_set import ActiveSetKKT, predicted_active
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.layout import shift_duals
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.qp import QP as _QP
from lucidgames.workers.solver import solve_game


def warm_qp(scenario: str, players: int, seed: int):
    """The exact-model QP of the first warm iteration: the previous equilibrium shifted by
    one knot, with its shifted multipliers (as a worker in the loop sees it)."""
    sc = make_scenario(scenario, players, seed)
    cold = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    X, U = dynamics.shift_plan(cold.X, cold.U, sc.spec.dt)
    y, mu = shift_duals(cold.dual_dynamics, cold.dual_inequality, sc.spec.n_knots)
    pb = GameProblem(sc.spec, X[:, 0], sc.theta)
    L = layout.layout_of(pb)
    lin = potential.linearise(pb, L.pack(X, U), y.transpose(1, 0, 2).ravel(), mu, 1e-4, 1e3)
    return L, lin, np.concatenate([-lin.c, lin.g]), predicted_active(mu, lin.g)


def clarabel_qp(L, lin, b):
    qp = _QP(L, L.HJ, SolverOptions(qp_tolerance=1e-10))
    out = qp.solve(lin.H_exact, lin.grad, lin.A_vals, b)
    assert out.ok
    return out


CASES = [("merging", 3, s) for s in range(1, 5)] + [("obstacle", 3, 0), ("overtaking", 4, 2), ("obstacle", 2, 3)]


@pytest.mark.parametrize("scenario,players,seed", CASES)
def test_predicted_active_set_gives_clarabels_qp_solution(scenario, players, seed):
    L, lin, b, guess = warm_qp(scenario, players, seed)
    ref = clarabel_qp(L, lin, b)
    out = ActiveSetKKT(L, L.HJ).solve(lin.H_exact, lin.grad, lin.A_vals, b, guess, 3)
    # these warm starts keep their active set through the first step (not every one does:
    # a wrong guess is the next test's)
    assert out is not None
    # Clarabel at 1e-10 against a direct solve: agreement to its accuracy, not round-off
    np.testing.assert_allclose(out.x, ref.x, atol=1e-6)
    np.testing.assert_allclose(out.z, ref.z, atol=1e-5 * max(1.0, np.max(np.abs(ref.z))))
    assert np.all(out.z[L.neq:] >= 0.0)


def test_a_wrong_guess_is_mended_or_refused():
    """The QP's active set less its strongest row is mended (the row is added back) to
    Clarabel's answer; every row guessed active is refused within one try, so that the
    caller goes to Clarabel."""
    L, lin, b, guess = warm_qp("merging", 3, 1)
    ref = clarabel_qp(L, lin, b)
    zi = ref.z[L.neq:]
    true_active = zi > 1e-6 * zi.max()
    assert true_active.sum() > 1, "the case has too few active rows: not exercised"
    guess = true_active.copy()
    guess[np.argmax(zi)] = False
    kkt = ActiveSetKKT(L, L.HJ)
    out = kkt.solve(lin.H_exact, lin.grad, lin.A_vals, b, guess, 3)
    assert out is not None and out.tries >= 2
    np.testing.assert_allclose(out.x, ref.x, atol=1e-6)
    assert kkt.solve(lin.H_exact, lin.grad, lin.A_vals, b, np.ones(L.nin, bool), 1) is None


def test_a_hessian_not_convex_on_the_active_rows_is_refused():
    """With H negated the linear system still has a solution, a saddle of the QP; the
    inertia check must refuse it, so that Clarabel (or the convex model) takes over."""
    L, lin, b, guess = warm_qp("merging", 3, 1)
    kkt = ActiveSetKKT(L, L.HJ)
    assert kkt.solve(lin.H_exact, lin.grad, lin.A_vals, b, guess, 3) is not None
    assert kkt.solve(-lin.H_exact, lin.grad, lin.A_vals, b, guess, 3) is None


@pytest.mark.parametrize("scenario,players,seed", [("obstacle", 3, 2), ("overtaking", 3, 1), ("merging", 4, 3)])
def test_the_shortcut_changes_the_speed_not_the_equilibrium(scenario, players, seed):
    """Against the equilibrium solved by Clarabel alone to 1e-8 (QP round-off leaves a floor of a few 1e-9)."""
    sc = make_scenario(scenario, players, seed)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    tight = SolverOptions(tol_stationarity=1e-8, tol_feasibility=1e-8, tol_complementarity=1e-8,
                          qp_active_set_tries=0)
    ref = solve_game(pb, options=tight)
    alone = solve_game(pb, options=SolverOptions(qp_active_set_tries=0))
    out = solve_game(pb)
    assert ref.solved and out.solved
    np.testing.assert_allclose(out.X, ref.X, atol=tol.SAME_EQUILIBRIUM)
    np.testing.assert_allclose(out.U, ref.U, atol=tol.SAME_EQUILIBRIUM)
    # the late exact QPs cost no interior-point iteration
    assert out.qp_iterations < alone.qp_iterations


def test_negative_tries_are_refused():
    with pytest.raises(ValueError, match="qp_active_set_tries"):
        SolverOptions(qp_active_set_tries=-1)
    with pytest.raises(ValueError, match="qp_active_set_tries"):
        SolverOptions.from_mapping({"qp_active_set_tries": 1.5})


def test_a_warm_start_from_the_plan_alone_guesses_the_tight_rows():
    """Without multipliers (a plan from elsewhere) the guess is the rows at their bound: the
    warm solve still settles its exact QPs on the active set and reaches the equilibrium the
    start with multipliers reaches."""
    sc = make_scenario("merging", 3, 2)
    cold = solve_game(GameProblem(sc.spec, sc.x0, sc.theta))
    X, U = dynamics.shift_plan(cold.X, cold.U, sc.spec.dt)
    pb = GameProblem(sc.spec, X[:, 0], sc.theta)
    duals = shift_duals(cold.dual_dynamics, cold.dual_inequality, sc.spec.n_knots)
    plan_only, with_duals = solve_game(pb, (X, U)), solve_game(pb, (X, U), warm_duals=duals)
    assert plan_only.solved and with_duals.solved
    assert plan_only.active_set_steps >= 1
    np.testing.assert_allclose(plan_only.X, with_duals.X, atol=tol.SAME_EQUILIBRIUM)
    g = np.array([0.5, 0.0, 1e-3, 2.0])
    np.testing.assert_array_equal(predicted_active(np.zeros(4), g), g < 1e-2)
