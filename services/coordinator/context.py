"""What a coordinator method reads of a step, and the solves it may ask for."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.dispatch.report import BatchReport
from lucidgames.services.estimation.estimator import Belief, Estimator, SigmaBatch

from .games import Games
from .pending import PendingBatch
from .state import SigmaWarm, StepClock, WarmStarts


@dataclass(frozen=True)
class StepContext:
    """One step as a method sees it: the observed state x (M, 4), the core's state at that point
    (read only), and the pool and clock to solve with. A method returns what it found; the core
    applies it."""

    spec: GameSpec
    x: np.ndarray
    step: int
    gap: float | None  # knots since the previous observation (None: none to measure from)
    prev_x: np.ndarray | None  # (M, 4) the previous observation's state, if the update measures from it
    belief: Belief
    warm: WarmStarts
    plan_theta: np.ndarray  # (M, 3) the parameters the plan's game is solved at
    robot_theta: np.ndarray  # (3,)
    solver: SolverOptions
    reselect: bool  # the plan's game is also solved from a cold start this step (RESELECT_STEPS)
    ahead: PendingBatch | None  # this step's batch, solved ahead
    estimator: Estimator
    games: Games
    clock: StepClock

    def sigma_batch(self, x_from: np.ndarray, warm: SigmaWarm | None, gap: float = 1) -> SigmaBatch:
        """The sigma-point games of this step's belief, played from x_from (M, 4) for an
        observation `gap` knots on."""
        starts, points = (None, None) if warm is None else (list(warm.starts), warm.points)
        return self.estimator.batch(self.belief, x_from, self.step, starts, points, gap, robot_theta=self.robot_theta)

    def solve_sigma(self, b: SigmaBatch, extra: tuple[GameJob, ...] = (), shift: int | None = None,
                    cold: tuple[GameJob, ...] = ()) -> tuple[BatchReport, SigmaWarm]:
        return self.games.sigma(b, extra, shift, cold, self.clock.games_due)

    def solve_plan(self, jobs: list[GameJob]) -> BatchReport:
        """The plan's games, urgent: the workers serve them before a batch solved ahead."""
        return self.games.solve(jobs, self.clock.games_due, urgent=True)

    def from_central(self, job: GameJob, r0: GameResult, k: int) -> GameJob:
        return self.games.from_central(job, r0, k)

    def local_options(self) -> SolverOptions:
        return self.clock.local_options(self.solver)

    def out_of_time(self) -> bool:
        return self.clock.out_of_time()
