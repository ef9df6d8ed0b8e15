"""The checks an answer passes before it is used, on real solves and on lies."""

from dataclasses import replace

import numpy as np

from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.dispatch.answers import check_answer
from lucidgames.services.tools.faults import impostor_results
from lucidgames.protocol.messages import SolveRequest, encode_solve_request
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.workers import dynamics
from lucidgames.workers.solver import solve_game


def _job(options=SolverOptions()):
    sc = make_scenario("overtaking", 3, 2)
    return GameJob("g", GameProblem(sc.spec, sc.x0, sc.theta), options=options)


def test_a_real_equilibrium_passes_and_a_rolled_out_one_claiming_solved_does_not():
    job = _job()
    honest = GameResult.from_solution("g", solve_game(job.problem, options=job.options))
    assert honest.solved and check_answer(job, honest) is None
    (lie,) = impostor_results(encode_solve_request(SolveRequest("b", (job,))))
    assert "not an equilibrium" in check_answer(job, lie)
    (nan,) = impostor_results(encode_solve_request(SolveRequest("b", (job,))), nan=True)
    assert "NaN" in check_answer(job, nan)


def test_an_iterate_stopped_early_passes_when_it_owns_to_its_violation_and_not_when_it_hides_it():
    """One SQP iteration from a cold start leaves the iterate off the dynamics (the step is
    from their linearisation): an honest worker says by how much; a lie claiming 0 m while
    off by more than the unconverged allowance is rejected."""
    job = _job(replace(SolverOptions(), max_iterations=1))
    early = GameResult.from_solution("g", solve_game(job.problem, options=job.options))
    off = float(np.max(np.abs(early.X[:, 1:] - dynamics.step(early.X[:, :-1], early.U, job.problem.spec.dt))))
    assert early.status == "max_iterations" and off > 0
    assert check_answer(job, early) is None
    X = early.X.copy()
    X[:, 1:, 0] += 1.0  # a metre off the dynamics at every knot
    hidden = replace(early, X=X, max_violation=0.0)
    why = check_answer(job, hidden)
    assert why is not None and "claims" in why  # off the bounds or the dynamics by more than it says
    owned = replace(early, X=X, max_violation=1.0)
    assert check_answer(job, owned) is None
