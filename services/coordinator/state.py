"""The coordinator core's state in named parts: where its games start from, the step's clock and
deadlines, and the observation before this one. The core alone assigns them."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.dispatch.report import MIN_BUDGET_S

# of a step's deadline: the games must be in by GAMES_SHARE of it, the local plan solves end by
# PLAN_SHARE; the rest is for the fallback, the check and publishing, and for an SQP iteration
# that overruns its budget on a busy machine
GAMES_SHARE = 0.55
PLAN_SHARE = 0.75
# the plan waits for the estimator's games solved ahead (their central game, the robust plan's
# update) until this share, leaving the rest for its own solve
WAIT_SHARE = 0.15
# the estimator's games of a step may take this many of its deadlines from its observation: past
# its own deadline the step ends without them, and their update lands at a later step
# (CoordinatorCore: thinned updates); past this window they are failed games
ESTIMATE_WINDOW = 8
# of the observed period: a deadline that follows the sensor (`--deadline auto`)
DEADLINE_SHARE = 0.85
PERIOD_WINDOW = 5  # observations whose intervals' median is the observed period (a deadline's share of it)
DEADLINE_RANGE_S = (0.02, 2.0)  # [s] a deadline that follows the sensor stays within these


@dataclass(frozen=True)
class SigmaWarm:
    """The next step's sigma-point games' warm starts: per sigma index ((X, U), duals or None)
    shifted to the next state, or None (a cold start); solved for the parameters points (S, q)."""

    starts: tuple
    points: np.ndarray


@dataclass(frozen=True)
class WarmStarts:
    """Where the next step's games start: the plan (X (M, N, 4), U (M, N-1, 2)) shifted a knot and
    its multipliers ((M, N-1, 4), (n_in,)), and the sigma-point games'."""

    plan: tuple[np.ndarray, np.ndarray] | None = None
    plan_duals: tuple[np.ndarray, np.ndarray] | None = None
    sigma: SigmaWarm | None = None

    def with_plan(self, plan, duals) -> "WarmStarts":
        return replace(self, plan=plan, plan_duals=duals)


@dataclass(frozen=True)
class LastObservation:
    """The observation the next one is measured against: its state x (M, 4) (None once a
    silence was too long to measure across), step and time [s]."""

    x: np.ndarray | None
    step: int
    t: float
    received: float | None = None  # time.monotonic() [s] when it arrived


class StepClock:
    """A step's time: when its observation came, when its games must be in and its local plan
    solves end (time.monotonic() [s]; None without a deadline), and the pace of observations."""

    def __init__(self, deadline_s: float | None, deadline_share: float | None = None,
                 first_period_s: float | None = None):
        if deadline_s is not None and not (np.isfinite(deadline_s) and deadline_s > 0):
            raise ValueError(f"deadline_s: need a positive time [s] or None, got {deadline_s!r}")
        if deadline_share is not None and not 0.0 < deadline_share <= 1.0:
            raise ValueError(f"deadline_share: need a share of the period in (0, 1] or None, got {deadline_share!r}")
        # a fixed deadline, or (deadline_s None) deadline_share of the observed period, of
        # first_period_s before one is observed (None: no deadline until then); this step's is
        # `deadline_s_now`
        self.deadline_s, self.deadline_share, self.first_period_s = deadline_s, deadline_share, first_period_s
        self.deadline_s_now: float | None = deadline_s
        self._intervals: list[float] = []
        self.received: float | None = None  # when this step's observation arrived
        self.interval: float | None = None  # [s] between the last two arrivals: the next one expected
        self.games_due: float | None = None
        self.plan_due: float | None = None
        self.wait_due: float | None = None  # the plan waits no longer for the estimator's games
        self.step_due: float | None = None  # the step's deadline: its estimator waits no longer
        self.estimate_due: float | None = None  # its estimator's games, solved ahead, fail after
        self.last_gap = 1.0  # knots between the last two observations: the next gap expected

    def start(self, received: float | None) -> float:
        """A step begins: its observation came at `received` (default now); returns that time."""
        now = time.monotonic()
        received = now if received is None else min(received, now)
        if self.received is not None:
            self.interval = received - self.received
            self._intervals = (self._intervals + [self.interval])[-PERIOD_WINDOW:]
        self.received = received
        d = self.deadline_s
        period = float(np.median(self._intervals)) if self._intervals else self.first_period_s
        if d is None and self.deadline_share is not None and period is not None:
            d = float(np.clip(self.deadline_share * period, *DEADLINE_RANGE_S))
        self.deadline_s_now = d
        self.games_due = None if d is None else received + GAMES_SHARE * d
        self.plan_due = None if d is None else received + PLAN_SHARE * d
        self.wait_due = None if d is None else received + WAIT_SHARE * d
        self.step_due = None if d is None else received + d
        self.estimate_due = None if d is None else received + ESTIMATE_WINDOW * d
        return received

    def out_of_time(self) -> bool:
        """Whether this step's plan deadline has passed (never without a deadline)."""
        return self.plan_due is not None and time.monotonic() >= self.plan_due

    def local_options(self, solver: SolverOptions) -> SolverOptions:
        """The options of a plan solved here: with a deadline, a budget that ends by the plan's
        deadline (the SQP stops there with status time_limit)."""
        if self.plan_due is None:
            return solver
        left = max(MIN_BUDGET_S, self.plan_due - time.monotonic())
        return solver if left >= solver.time_limit_s else replace(solver, time_limit_s=left)

    def next_estimate_due(self) -> float | None:
        """When the estimator's games of the next step fail, as far as it is known now: the
        estimator's window after the observation expected next (moved when it comes)."""
        if self.deadline_s_now is None:
            return None
        now = time.monotonic()
        expected = now if self.interval is None else max(now, self.received + self.interval)
        return expected + ESTIMATE_WINDOW * self.deadline_s_now
