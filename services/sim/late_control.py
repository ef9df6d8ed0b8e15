"""What the simulated robot does when its control does not come in time: what docs/protocol.md
asks of a robot. It never holds an old control: it follows the newest control's plan, read at
the time now, while that plan is at most `safety.PLAN_FRESH_S` old (or, mid-manoeuvre, while braking
would take it off the road), and brakes in its lane after that (the coordinator's own
minimal-risk manoeuvre)."""

from __future__ import annotations

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import Control
from lucidgames.services.planning.safety import TimedPlan, minimal_risk, read_on


def plan_controls(X: np.ndarray, dt: float) -> np.ndarray:
    """The controls (N-1, 2) [rad/s, m/s^2] a unicycle plan of states X (N, 4), a knot of dt [s]
    apart, holds over its knots: its heading's and speed's change over each, per second."""
    return np.stack([np.diff(X[:, 2]), np.diff(X[:, 3])], axis=1) / dt


def late_control(spec: GameSpec, last: Control | None, last_t: float | None, t: float,
                 x: np.ndarray) -> tuple[np.ndarray, bool]:
    """(the control (2,) for a robot whose control for time t [s] is late, whether it is the
    minimal-risk manoeuvre): the plan of `last`, the newest control, received for the
    observation at last_t [s], read on as the coordinator reads its own (`read_on`); else braking
    in the lane from x (M, 4)."""
    if last is not None and last_t is not None:
        X = np.asarray(last.plan, float)
        if len(X) >= 2 and np.all(np.isfinite(X)):
            b = spec.bounds
            U = plan_controls(X, spec.dt)
            U = np.stack([np.clip(U[:, 0], -b.yaw_rate_max, b.yaw_rate_max), np.clip(U[:, 1], b.accel_min, b.accel_max)], 1)
            u, _, braking = read_on(spec, TimedPlan(last_t, X, U, spec.dt), t, spec.dt, x)
            if u is not None:
                return u, False
            if braking is not None:
                return braking[0], True
    return minimal_risk(spec, x)[0], True
