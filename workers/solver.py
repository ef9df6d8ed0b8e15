"""The game solver's entry points: one game, or several iterated together.

`solve_game(problem, warm_start, options, warm_duals) -> GameSolution` is a pure function of its
arguments: nothing outlives a call but this thread's QP workspaces (`workers.qp`), a cache of
setup work that changes no result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .lockstep import Lockstep
from .sqp import initial_guess, kkt_at
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.solution import GameSolution, SolverOptions

__all__ = ["Lockstep", "initial_guess", "kkt_at", "solve_game", "solve_games"]


def solve_game(
    problem: GameProblem,
    warm_start: tuple[np.ndarray, np.ndarray] | None = None,
    options: SolverOptions = SolverOptions(),
    warm_duals: tuple[np.ndarray, np.ndarray] | None = None,
) -> GameSolution:
    """Solve the game from a cold start or from a warm start (X (M, N, 4), U (M, N-1, 2)).

    The initial state of the warm start is replaced by problem.x0. Non-convergence is
    reported in the status, never raised.
    """
    return solve_games([problem], [warm_start], [options], [warm_duals])[0]


def solve_games(
    problems: Sequence[GameProblem],
    warm_starts: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    options: Sequence[SolverOptions] | None = None,
    warm_duals: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    on_solved: Callable[[int, GameSolution], None] | None = None,
) -> list[GameSolution]:
    """Solve several games, each as `solve_game` would, in lock-step (`Lockstep`).
    `on_solved(i, solution)` is called as game i ends, before the others have."""
    n = len(problems)
    warm_starts = [None] * n if warm_starts is None else list(warm_starts)
    options = [SolverOptions()] * n if options is None else list(options)
    warm_duals = [None] * n if warm_duals is None else list(warm_duals)
    if not len(warm_starts) == len(options) == len(warm_duals) == n:
        raise ValueError("solve_games: one warm start, options and warm duals (or None) per problem")
    out: list = [None] * n
    pool = Lockstep()

    def done(i: int, sol: GameSolution) -> None:
        if options[i].certify:
            from .certificates import certify

            sol = certify(problems[i], sol)
        out[i] = sol
        if on_solved is not None:
            on_solved(i, sol)

    for i in range(n):
        pool.add(problems[i], warm_starts[i], options[i], warm_duals[i], lambda sol, i=i: done(i, sol))
    while pool:
        pool.round()
    return out
