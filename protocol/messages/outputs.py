"""What the coordinator publishes besides the control: the prediction, the belief, a status of
each step and errors. Each has a dataclass, an encoder and a decoder."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..codec import DecodeError, encode_as, looks_like_json, unpack_any

from .wire import BELIEF_SCHEMA, PROTOCOL_VERSION, STATUS_SCHEMA, _array, _envelope, _field


@dataclass(frozen=True, kw_only=True)
class Prediction:
    """The joint trajectory X_mean (M, N, 4) at the belief mean (the others' rows are their
    prediction), the sigma points' X_sigma (S, M, N, 4), the safety ellipses' centres (A, N-1, 2)
    and shape matrices (A, N-1, 2, 2) ((p-c)^T E (p-c) = 1) or None. Tracked vehicles: ids (M,) of
    X_mean's rows, and those left out of the game, other_ids (K,), at constant velocity X_others
    (K, N, 4). With a mixture prediction: the hypotheses' names (H,) and each row's weights
    (M, H) (the robot's row NaN). [m, rad, m/s]"""

    scene: str
    step: int
    t: float  # [s]
    X_mean: np.ndarray
    X_sigma: np.ndarray
    ellipse_centers: np.ndarray | None = None
    ellipse_shapes: np.ndarray | None = None
    ids: tuple[str, ...] = ()
    other_ids: tuple[str, ...] = ()
    X_others: np.ndarray | None = None
    hypotheses: tuple[str, ...] = ()
    weights: np.ndarray | None = None


def prediction_map(p: Prediction) -> dict:
    msg = {"v": PROTOCOL_VERSION, "kind": "prediction", "scene": p.scene, "step": p.step, "t": p.t,
           "X_mean": p.X_mean, "X_sigma": p.X_sigma, "ellipse_centers": p.ellipse_centers,
           "ellipse_shapes": p.ellipse_shapes}
    if p.ids:
        msg.update(ids=list(p.ids), other_ids=list(p.other_ids), X_others=p.X_others)
    if p.weights is not None:
        msg.update(hypotheses=list(p.hypotheses), weights=np.asarray(p.weights, float))
    return msg


def encode_prediction(p: Prediction, fmt: str = "msgpack") -> bytes:
    return encode_as(prediction_map(p), fmt)


def _names(d: dict, name: str, where: str) -> tuple[str, ...]:
    v = _field(d, name, list, where, optional=True) or []
    if not all(isinstance(s, str) for s in v):
        raise DecodeError(f"{where}.{name}: expected a list of strings")
    return tuple(v)


def _weights(msg: dict, M: int, w: str) -> np.ndarray | None:
    """The mixture's weights (M, H); the robot's row is NaN (null in JSON)."""
    v = _field(msg, "weights", (np.ndarray, list), w, optional=True)
    if isinstance(v, list):
        try:
            v = np.array([[np.nan if e is None else e for e in row] for row in v], dtype=np.float64)
        except (TypeError, ValueError):
            raise DecodeError(f"{w}.weights: expected ({M}, H) numbers or nulls") from None
    if v is not None and (v.ndim != 2 or v.shape[0] != M or v.dtype.kind != "f"):
        raise DecodeError(f"{w}.weights: expected a float array ({M}, H), got {v.shape}")
    return v


def decode_prediction(data: bytes) -> Prediction:
    """A prediction in MessagePack or JSON."""
    msg = _envelope(data, "prediction", text=looks_like_json(data))
    w = "prediction"
    X = _array(msg, "X_mean", w, (None, None, 4))
    M, N = X.shape[:2]
    weights = _weights(msg, M, w)
    return Prediction(scene=_field(msg, "scene", str, w), step=_field(msg, "step", int, w),
                      t=float(_field(msg, "t", (int, float), w)), X_mean=X, X_sigma=_array(msg, "X_sigma", w, (None, M, N, 4)),
                      ellipse_centers=_array(msg, "ellipse_centers", w, (None, N - 1, 2), optional=True),
                      ellipse_shapes=_array(msg, "ellipse_shapes", w, (None, N - 1, 2, 2), optional=True),
                      ids=_names(msg, "ids", w), other_ids=_names(msg, "other_ids", w),
                      X_others=_array(msg, "X_others", w, (None, N, 4), optional=True),
                      hypotheses=_names(msg, "hypotheses", w), weights=weights)


@dataclass(frozen=True, kw_only=True)
class BeliefReport:
    """The belief over the others' parameters: mean (q,) and covariance (q, q) of each vehicle
    but the robot's desired speed [m/s], desired lateral position [m] and aggressiveness [-]."""

    scene: str
    step: int
    t: float  # [s]
    agents: tuple  # row indices of the observation's x, or tracked vehicles' ids
    param_names: tuple[str, ...]
    mean: np.ndarray
    cov: np.ndarray


def belief_map(b: BeliefReport) -> dict:
    """The belief as plain values only, so any MessagePack (or JSON) client reads it."""
    return {"schema": BELIEF_SCHEMA, "scene": b.scene, "step": int(b.step), "t": float(b.t),
            "agents": [a if isinstance(a, str) else int(a) for a in b.agents], "param_names": list(b.param_names),
            "mean": [float(v) for v in b.mean], "cov": [[float(v) for v in row] for row in b.cov]}


def _schema(data: bytes | dict, schema: str) -> dict:
    d = unpack_any(bytes(data)) if isinstance(data, (bytes, bytearray)) else data
    if not isinstance(d, dict) or d.get("schema") != schema:
        raise DecodeError(f"expected a map of schema {schema!r}")
    return d


def decode_belief(data: bytes | dict) -> BeliefReport:
    """A belief as published (MessagePack bytes) or as a map already read (from JSON, say)."""
    d, w = _schema(data, BELIEF_SCHEMA), "belief"
    names = _names(d, "param_names", w)
    q = len(names)
    agents = _field(d, "agents", list, w)
    if not all(isinstance(a, (int, str)) and not isinstance(a, bool) for a in agents):
        raise DecodeError(f"{w}.agents: expected row indices or ids")
    cov = np.zeros((0, 0)) if q == 0 and _field(d, "cov", list, w) == [] else _array(d, "cov", w, (q, q))
    return BeliefReport(scene=_field(d, "scene", str, w), step=_field(d, "step", int, w),
                        t=float(_field(d, "t", (int, float), w)), agents=tuple(agents), param_names=names,
                        mean=np.zeros(0) if q == 0 else _array(d, "mean", w, (q,)), cov=cov)


@dataclass(frozen=True, kw_only=True)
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
    dropped_observations: int = 0  # so far: the oldest of a full inbox, dropped unread for a newer one
    # the update's trust signals, per agent in the game but the robot (empty without an update):
    # its normalised innovation squared (chi-square, 4 degrees of freedom, where the model fits),
    # and the share of each parameter's variance the update removed (near 0: nothing learnt of it)
    nis: tuple[float, ...] = ()
    information: tuple[tuple[float, float, float], ...] = ()


def status_map(s: StepStatus) -> dict:
    d = {f.name: getattr(s, f.name) for f in fields(s)}
    d["inflated"] = [int(a) for a in s.inflated]
    d["in_game"] = list(s.in_game)
    d["out_of_game"] = {vid: why for vid, why in s.out_of_game}
    d["nis"] = [float(v) for v in s.nis]
    d["information"] = [[float(v) for v in row] for row in s.information]
    return {"schema": STATUS_SCHEMA, **d}


_STATUS_TYPES = {"scene": str, "step": int, "players": int, "games": int, "failed": int, "redispatched": int,
                 "update": str, "plan_status": str, "fallback": str, "reselected": bool,
                 "skipped_observations": int, "refused_observations": int, "late": int, "dropped_observations": int}


def decode_status(data: bytes | dict) -> StepStatus:
    """A step's status as published, or as a map already read."""
    d, w = _schema(data, STATUS_SCHEMA), "status"
    newer = ("late", "dropped_observations")  # fields a peer of an earlier release does not send
    kw = {k: _field(d, k, t, w, optional=k in newer) for k, t in _STATUS_TYPES.items()}
    for k in newer:
        kw[k] = kw[k] or 0
    for k in ("t", "step_time_s", "control_latency_s"):
        kw[k] = float(_field(d, k, (int, float), w, optional=k == "control_latency_s") or 0.0)
    kw["inflated"] = tuple(_field(d, "inflated", list, w))
    kw["in_game"] = _names(d, "in_game", w)
    out = _field(d, "out_of_game", dict, w, optional=True) or {}
    kw["out_of_game"] = tuple((str(k), str(v)) for k, v in out.items())
    nis = _field(d, "nis", list, w, optional=True) or []
    info = _field(d, "information", list, w, optional=True) or []
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in nis):
        raise DecodeError(f"{w}.nis: expected numbers")
    if not all(isinstance(r, list) and len(r) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                           for v in r) for r in info):
        raise DecodeError(f"{w}.information: expected rows of 3 numbers")
    kw["nis"] = tuple(float(v) for v in nis)
    kw["information"] = tuple(tuple(float(v) for v in r) for r in info)
    return StepStatus(**kw)


@dataclass(frozen=True)
class ErrorReport:
    """An observation refused, or a step that failed: where, why, and the observation's step
    when it is known (a message that did not decode has none)."""

    where: str
    error: str
    step: int | None = None


def error_map(e: ErrorReport) -> dict:
    """`step` lets whoever waits for that step's control stop waiting."""
    return {"v": PROTOCOL_VERSION, "kind": "error", "where": e.where, "error": e.error, "step": e.step}


def encode_error(e: ErrorReport, fmt: str = "msgpack") -> bytes:
    return encode_as(error_map(e), fmt)


def decode_error(data: bytes) -> ErrorReport:
    """An error report in MessagePack or JSON."""
    msg = _envelope(data, "error", text=looks_like_json(data))
    step = msg.get("step")
    return ErrorReport(_field(msg, "where", str, "error"), _field(msg, "error", str, "error"),
                       step if isinstance(step, int) and not isinstance(step, bool) else None)


def error_step(data: bytes) -> int | None:
    """The step an error report is about, or None (not known, or not an error report)."""
    try:
        return decode_error(data).step
    except DecodeError:
        return None
