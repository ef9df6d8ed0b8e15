"""What one coordinator step gives: the control, the plan, the prediction and what happened."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lucidgames.services.estimation.estimator import Belief
from lucidgames.services.planning.planner import Ellipses


@dataclass(frozen=True, kw_only=True)
class StepOutput:
    step: int
    t: float
    u: np.ndarray  # (2,) robot control to apply [rad/s, m/s^2]
    plan: np.ndarray  # (N, 4) robot's planned states
    prediction: np.ndarray  # (M, N, 4) predicted joint trajectory (agents' rows are the prediction)
    belief: Belief | None
    ellipses: Ellipses | None
    sigma_trajectories: np.ndarray | None  # (S, M, N, 4) from the current state
    step_time_s: float
    games: int
    redispatched: int
    failed: int
    plan_status: str
    robust_fallback: bool
    stuck_fallback: bool = False  # the control came from the constant-velocity plan (STUCK_STEPS)
    # the plan is the cold start's equilibrium, of lower potential, and another one than the
    # warm start's (a car's position somewhere more than a radius apart; RESELECT_STEPS)
    reselected: bool = False
    update: str = ""  # the measurement update: "done", or why there was none
    inflated: tuple[int, ...] = ()  # agents whose covariance the innovation gate widened
    # the update's trust signals per agent (`EstimatorStep`): None without an update
    nis: np.ndarray | None = None  # (A,)
    information: np.ndarray | None = None  # (A, 3)
    in_game: tuple[str, ...] = ()  # tracked vehicles: the ids of the game's rows
    out_of_game: tuple[tuple[str, str], ...] = ()  # tracked vehicles left out: (id, why)
    others: tuple[tuple[str, ...], np.ndarray] | None = None  # (ids (K,), constant-velocity X (K, N, 4))
    late: int = 0  # games that missed the step's deadline (failed, the estimator's policy took over)
    # tracked vehicles with a mixture prediction: the weights (M, H) of the hypotheses
    # (services.estimation.hypotheses.HYPOTHESES) behind each row of `prediction` (the robot's NaN)
    weights: np.ndarray | None = None
    sigma_weights: np.ndarray | None = None  # (S,) the UKF mean weights of sigma_trajectories
    control_latency_s: float = 0.0  # [s] from the observation's arrival to the control
    # why the control is not this step's plan's first: "" (it is), "previous plan: ..." (the
    # newest checked plan read at this time) or "minimal-risk: ..." (braking in the lane)
    fallback: str = ""
    unsolved: int = 0  # of this step's games, those answered without converging (never a plan)
