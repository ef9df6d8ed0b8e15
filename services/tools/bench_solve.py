"""`lucidgames bench solve`: cold and warm solve times over sampled games."""

from __future__ import annotations

import numpy as np

from lucidgames.workers import dynamics
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.layout import shift_duals
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.solver import solve_game

from lucidgames.services.scene.scenarios import make_scenario


def bench_solve(players: list[int], games: int, scenario: str = "merging", progress=None) -> dict:
    results = []
    opts = SolverOptions()
    for M in players:
        cold_t, warm_t, cold_i, warm_i, failed = [], [], [], [], 0
        for seed in range(games):
            sc = make_scenario(scenario, M, seed)
            pb = GameProblem(sc.spec, sc.x0, sc.theta)
            cold = solve_game(pb, options=opts)
            # the system moves one step along the plan, then the shifted plan and its
            # shifted multipliers warm-start (as the loop's workers do)
            X, U = dynamics.shift_plan(cold.X, cold.U, sc.spec.dt)
            duals = shift_duals(cold.dual_dynamics, cold.dual_inequality, sc.spec.n_knots)
            warm = solve_game(GameProblem(sc.spec, X[:, 0], sc.theta), (X, U), opts, duals)
            failed += (not cold.solved) + (not warm.solved)
            cold_t.append(cold.solve_time_s); warm_t.append(warm.solve_time_s)
            cold_i.append(cold.iterations); warm_i.append(warm.iterations)
            if progress:
                progress()
        results.append({
            "players": M, "games": games, "scenario": scenario,
            "cold_median_ms": 1e3 * float(np.median(cold_t)), "warm_median_ms": 1e3 * float(np.median(warm_t)),
            "cold_median_iterations": float(np.median(cold_i)), "warm_median_iterations": float(np.median(warm_i)),
            "not_solved": failed,
        })
    return {"benchmark": "solve", "results": results}
