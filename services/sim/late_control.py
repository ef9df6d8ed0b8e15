"""What the simulated robot does when its control does not come in time: what docs/protocol.md
asks of a robot. It never holds an old control: it follows the newest control's plan, read at
the time now, while that plan is at most `PLAN_FRESH_S` old (or, mid-manoeuvre, while braking
would take it off the road), and brakes in its lane after that (the coordinator's own
minimal-risk manoeuvre)."""

from __future__ import annotations

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import Control
from lucidgames.services.coordinator.core import PLAN_FRESH_S
from lucidgames.services.planning.safety import leaves_road, minimal_risk


def plan_control(X: np.ndarray, k: int, dt: float) -> np.ndarray:
    """The control (2,) [rad/s, m/s^2] a unicycle plan of states X (N, 4), a knot of dt [s]
    apart, holds over its knot k: its heading's and speed's change over the knot, per second."""
    return np.array([(X[k + 1, 2] - X[k, 2]) / dt, (X[k + 1, 3] - X[k, 3]) / dt])


def late_control(spec: GameSpec, last: Control | None, last_t: float | None, t: float,
                 x: np.ndarray) -> tuple[np.ndarray, bool]:
    """(the control (2,) for a robot whose control for time t [s] is late, whether it is the
    minimal-risk manoeuvre): the plan of `last`, the newest control, received for the
    observation at last_t [s], read at t while fresh; else braking in the lane from x (M, 4)."""
    braking = minimal_risk(spec, x)
    # past its freshness a plan mid-manoeuvre is finished while braking would leave the road,
    # as the coordinator does
    fresh = last_t is not None and (t - last_t <= PLAN_FRESH_S + 1e-9 or leaves_road(spec, braking[1]))
    if last is not None and fresh:
        k = int(np.floor((t - last_t) / spec.dt + 1e-9))
        X = np.asarray(last.plan, float)
        if 0 <= k < len(X) - 1 and np.all(np.isfinite(X[k:k + 2])):
            b = spec.bounds
            u = plan_control(X, k, spec.dt)
            return np.array([np.clip(u[0], -b.yaw_rate_max, b.yaw_rate_max),
                             np.clip(u[1], b.accel_min, b.accel_max)]), False
    return braking[0], True
