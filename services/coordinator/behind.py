"""Thinned updates: a step's estimator batch, solved ahead, that was not in by the step's deadline.

The control never waits for the estimator. A batch still out when its step's deadline comes is
kept (`Behind`); the steps after it take no games of their own and skip their update, until the
batch is in (or its games fail at the end of the estimator's window, `state.ESTIMATE_WINDOW`).
Its update then lands: the filter's update of that step, from that step's observation, moved on
to the time now by the time update; the next batch starts from the state now.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from lucidgames.services.estimation.estimator import Estimator

from .games import Games
from .methods import Estimate, StepContext

log = logging.getLogger(__name__)

DEFERRED = "deferred: its games were not in by the step's deadline; the update lands at a later step"




@dataclass(frozen=True)
class Behind:
    """A step whose batch solved ahead was not in by its deadline: its context and estimate, to
    finish its update when the batch is in; the step [-] and its observation's time [s]."""

    ctx: StepContext
    est: Estimate
    step: int
    t: float




def waiting(d: Behind) -> str:
    return f"skipped: the estimator is behind, step {d.step}'s games are still being solved"


def land(d: Behind, strategy, est: Estimator, games: Games, t: float) -> tuple[str, Estimate | None]:
    """(this step's update, skipped and why; step d.step's update if its batch is in: its belief
    moved on to time t [s], its games' warm starts to the state now)."""
    if not d.est.pending.done():
        return waiting(d), None
    try:
        late = strategy.measure(d.ctx, d.est, d.est.pending.result())
    except Exception as exc:  # an update that cannot be had is dropped: the belief stands
        log.warning("a late update was dropped: %s: %s", type(exc).__name__, exc)
        return "skipped: a late update failed", None
    knots = max(0.0, (t - d.t) / d.ctx.spec.dt)
    belief = None if late.belief is None else est.time_update(late.belief, knots)
    warm = None if late.sigma_warm is None else games.shift_warm(late.sigma_warm, int(round(knots)))
    update = late.update if late.update != "done" else f"done late: step {d.step}'s, {t - d.t:.2f} s on"
    return f"skipped: step {d.step}'s update landed instead", replace(late, belief=belief, sigma_warm=warm,
                                                                       update=update)
