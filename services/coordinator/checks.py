"""What an observation must be before a step takes it: the next one in step and time, by no more
than a scene can move on, and every row a plausible vehicle of the scene.

An observation's time may run ahead of the coordinator's own clock since the last observation it
took by at most `MAX_AHEAD_S` (its steps by at most `MAX_STEP_RATE` a second of it, and a few):
one message far in the future would otherwise become the baseline against which every real
observation after it is refused. A sensor that starts anew sends `reset`."""

from __future__ import annotations

import numpy as np

from lucidgames.protocol.game import GameSpec
from lucidgames.protocol.messages import Observation

# An observation may move the scene on by at most this much; a larger jump would become the
# baseline every later observation is measured against (send `reset` to start anew instead)
MAX_STEP_JUMP = 10_000
MAX_TIME_JUMP_S = 600.0  # [s]
MAX_AHEAD_S = 2.0  # [s] an observation's time past the wall time since the last one taken (13 periods of 0.15 s)
MAX_STEP_RATE = 100.0  # [1/s] steps a second of observation time (a 100 Hz sensor), plus STEP_SLACK
STEP_SLACK = 10
FAR_OFF_ROAD_M = 50.0  # [m] a state this far beyond the road's edges is no observation of this scene


def check_advance(obs: Observation, prev_step: int, prev_t: float | None, elapsed_s: float | None = None) -> None:
    """Refuse an observation whose step or time does not advance from the previous one's
    (prev_step -1 and prev_t None before the first), or moves the scene on by more than a
    scene can move: past MAX_STEP_JUMP or MAX_TIME_JUMP_S, or, with `elapsed_s` (the wall time
    [s] since the previous observation was taken), by more time than that and MAX_AHEAD_S."""
    if obs.step <= prev_step:
        raise ValueError(f"observation: step {obs.step} is not after {prev_step}")
    if prev_t is None:
        return
    if not obs.t > prev_t:
        raise ValueError(f"observation: t {obs.t} s is not after the previous observation's {prev_t} s")
    steps, seconds = obs.step - prev_step, obs.t - prev_t
    if steps > MAX_STEP_JUMP or seconds > MAX_TIME_JUMP_S:
        raise ValueError(f"observation: a jump of {steps} steps and {seconds:.4g} s is more than "
                         f"{MAX_STEP_JUMP} steps or {MAX_TIME_JUMP_S:g} s; send reset to start the scene anew")
    if elapsed_s is not None and (seconds > elapsed_s + MAX_AHEAD_S or steps > MAX_STEP_RATE * seconds + STEP_SLACK):
        raise ValueError(f"observation: {steps} steps and {seconds:.4g} s after the previous one, which came "
                         f"{elapsed_s:.4g} s ago: more than {MAX_AHEAD_S:g} s ahead of this coordinator's clock, "
                         f"or more than {MAX_STEP_RATE:g} steps a second; send reset to start the scene anew")


def implausible(spec: GameSpec, x: np.ndarray, prev: np.ndarray | None, seconds: float | None) -> list[str]:
    """Why each row of x (M, 4) cannot be a vehicle of this scene, if it cannot: a speed past
    twice the speed bound, a place far off the road, or a move from its previous state (M, 4)
    faster than that in the time since."""
    road, vmax = spec.road, 2.0 * spec.bounds.speed_max
    out = []
    for i, s in enumerate(x):
        why = None
        if not -1.0 <= s[3] <= vmax:
            why = f"speed {s[3]:.4g} m/s outside [-1, {vmax:g}]"
        elif not road.lowest() - FAR_OFF_ROAD_M <= s[1] <= road.y_max + FAR_OFF_ROAD_M:
            why = f"y {s[1]:.4g} m is more than {FAR_OFF_ROAD_M:g} m off the road"
        elif prev is not None and seconds is not None and np.linalg.norm(s[:2] - prev[i, :2]) > vmax * seconds + 5.0:
            why = f"moved {np.linalg.norm(s[:2] - prev[i, :2]):.4g} m in {seconds:.4g} s"
        out.append(why)
    return out


def check_plausible(spec: GameSpec, x: np.ndarray, prev: np.ndarray | None, seconds: float | None) -> None:
    bad = [(i, why) for i, why in enumerate(implausible(spec, x, prev, seconds)) if why]
    if bad:
        raise ValueError("observation: implausible state(s): " + "; ".join(f"row {i}: {w}" for i, w in bad))


def checked_state(spec: GameSpec, obs: Observation, prev_step: int, prev_t: float | None,
                  prev_x: np.ndarray | None, elapsed_s: float | None = None) -> np.ndarray:
    """The observation's joint state x (M, 4), once it is the next one and plausible."""
    x = np.asarray(obs.x, float)
    if x.shape != (spec.n_players, 4):
        raise ValueError(f"observation: x has shape {x.shape}, expected {(spec.n_players, 4)}")
    check_advance(obs, prev_step, prev_t, elapsed_s)
    check_plausible(spec, x, prev_x, None if prev_t is None else obs.t - prev_t)
    return x
