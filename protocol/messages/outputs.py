"""What the coordinator publishes besides the control: the prediction, the belief, a status of
each step and errors."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


from ..codec import DecodeError, pack

from .wire import PROTOCOL_VERSION, BELIEF_SCHEMA, STATUS_SCHEMA, _envelope


def encode_prediction(scene: str, step: int, t: float, X_mean: np.ndarray, X_sigma: np.ndarray,
                      ellipse_centers: np.ndarray | None, ellipse_shapes: np.ndarray | None,
                      ids: tuple[str, ...] = (), other_ids: tuple[str, ...] = (),
                      X_others: np.ndarray | None = None, hypotheses: tuple[str, ...] = (),
                      weights: np.ndarray | None = None) -> bytes:
    """X_mean (M, N, 4) at the belief mean; X_sigma (S, M, N, 4) per sigma point; ellipses
    (A, N-1, 2) centres and (A, N-1, 2, 2) shape matrices E ((p-c)^T E (p-c) = 1). Tracked
    vehicles: ids (M,) of X_mean's rows, and the vehicles left out of the game, other_ids (K,),
    at constant velocity, X_others (K, N, 4). With a mixture prediction: the hypotheses' names
    (H,) and each row's weights (M, H) (the robot's row: NaN)."""
    msg = {"v": PROTOCOL_VERSION, "kind": "prediction", "scene": scene, "step": step, "t": t,
           "X_mean": X_mean, "X_sigma": X_sigma, "ellipse_centers": ellipse_centers, "ellipse_shapes": ellipse_shapes}
    if ids:
        msg.update(ids=list(ids), other_ids=list(other_ids), X_others=X_others)
    if weights is not None:
        msg.update(hypotheses=list(hypotheses), weights=np.asarray(weights, float))
    return pack(msg)


def belief_map(scene: str, step: int, t: float, agents: list, param_names: list[str],
               mean: np.ndarray, cov: np.ndarray) -> dict:
    """The belief as plain values only, so any MessagePack (or JSON) client reads it."""
    return {"schema": BELIEF_SCHEMA, "scene": scene, "step": int(step), "t": float(t),
            "agents": [a if isinstance(a, str) else int(a) for a in agents], "param_names": list(param_names),
            "mean": [float(v) for v in mean], "cov": [[float(v) for v in row] for row in cov]}


@dataclass(frozen=True)
class StepStatus:
    """What one coordinator step did, published on `<ns>/<scene>/report` as plain values."""

    scene: str
    step: int
    t: float  # [s] of the observation
    players: int  # vehicles in the game, the robot included
    games: int  # solved for this step, on the pool or here
    failed: int  # of those, not solved (the estimator's policy took over)
    redispatched: int
    update: str  # the measurement update: "done", or "none: ..." / "skipped: ..." and why
    inflated: tuple[int, ...]  # agents whose covariance the innovation gate widened
    plan_status: str
    fallback: str  # "" or what gave the control: "robust without ellipses", "constant velocity"
    reselected: bool
    skipped_observations: int  # so far: valid observations passed over for a newer one
    refused_observations: int  # so far
    step_time_s: float
    late: int = 0  # of this step's games, those that missed its deadline (among the failed)
    in_game: tuple[str, ...] = ()  # tracked vehicles' ids in the game, the robot first
    out_of_game: tuple[tuple[str, str], ...] = ()  # (id, why) of the others, predicted at constant velocity
    control_latency_s: float = 0.0  # from the observation's arrival to the control's publication


def status_map(s: StepStatus) -> dict:
    d = {f.name: getattr(s, f.name) for f in fields(s)}
    d["inflated"] = [int(a) for a in s.inflated]
    d["in_game"] = list(s.in_game)
    d["out_of_game"] = {vid: why for vid, why in s.out_of_game}
    return {"schema": STATUS_SCHEMA, **d}


def encode_error(where: str, message: str, step: int | None = None) -> bytes:
    """An error report; `step` is the observation's step when it is known (a message that
    did not decode has none), so that whoever waits for that step's control can stop."""
    return pack({"v": PROTOCOL_VERSION, "kind": "error", "where": where, "error": message, "step": step})


def error_step(data: bytes) -> int | None:
    """The step an error report is about, or None (not known, or not an error report)."""
    try:
        msg = _envelope(data, "error")
    except DecodeError:
        return None
    step = msg.get("step")
    return step if isinstance(step, int) and not isinstance(step, bool) else None
