"""One sampled game solved from a cold start, reported as a plain mapping."""

from __future__ import annotations

from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.solution import GameSolution, SolverOptions
from lucidgames.workers.solver import solve_game

from lucidgames.services.scene.scenarios import make_scenario


def solution_report(sol: GameSolution) -> dict:
    return {
        "status": sol.status.value,
        "iterations": sol.iterations,
        "qp_iterations": sol.qp_iterations,
        "active_set_steps": sol.active_set_steps,
        "solve_time_s": sol.solve_time_s,
        "kkt_residual": None if sol.kkt_residual is None else sol.kkt_residual.tolist(),
        "best_response_gap": None if sol.best_response_gap is None else sol.best_response_gap.tolist(),
        "min_clearance_m": sol.min_clearance_m,
        "max_violation": sol.max_violation,
        "stationarity": sol.stationarity,
    }


def solve_scenario(scenario: str, players: int, seed: int, options: SolverOptions | None = None) -> dict:
    sc = make_scenario(scenario, players, seed)
    opts = options or SolverOptions(certify=True)
    sol = solve_game(GameProblem(sc.spec, sc.x0, sc.theta), options=opts)
    out = {"scenario": scenario, "players": players, "seed": seed}
    out.update(solution_report(sol))
    return out
