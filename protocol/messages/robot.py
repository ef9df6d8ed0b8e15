"""The robot's messages: an observation in, a control out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


from ..codec import DecodeError, encode_as, looks_like_json

from .wire import PROTOCOL_VERSION, MAX_ID_CHARS, MAX_OBSERVATION_BYTES, _field, _array, _envelope

MAX_POSITION_STD_M = 10.0  # [m] a detection less sure of where the car is says nothing of it


@dataclass(frozen=True)
class Observation:
    """The observed joint state x (M, 4) at step `step`, time t [s]; player 0 is the robot.
    A perception stack's observation may leave a row's heading and speed unmeasured (NaN), and
    give each row's position noise `position_std` (M,) [m]."""

    scene: str
    step: int
    t: float
    x: np.ndarray
    # the scene starts anew with this observation: belief, plans and step and time counters
    reset: bool = False
    ids: tuple[str, ...] | None = None  # (M,) the vehicles' ids, row by row; None: the rows are fixed
    position_std: np.ndarray | None = None  # (M,) [m]; None: the coordinator's default

    @property
    def positions_only(self) -> np.ndarray:
        """(M,) whether each row's heading or speed is unmeasured."""
        return np.any(np.isnan(np.asarray(self.x, float)[:, 2:4]), axis=1)


def encode_observation(o: Observation, fmt: str = "msgpack") -> bytes:
    msg = {"v": PROTOCOL_VERSION, "kind": "observation", "scene": o.scene, "step": o.step, "t": o.t,
           "x": np.asarray(o.x, float)}
    if o.reset:
        msg["reset"] = True
    if o.ids is not None:
        msg["ids"] = list(o.ids)
    if o.position_std is not None:
        msg["position_std"] = np.asarray(o.position_std, float)
    if fmt == "json" and np.any(np.isnan(msg["x"])):
        msg["x"] = [[None if np.isnan(v) else float(v) for v in row] for row in msg["x"]]
    return encode_as(msg, fmt)


def decode_observation(data: bytes, players: int | None = None) -> Observation:
    """An observation in MessagePack (x as an array map or a plain nested list) or in JSON (a
    payload that starts with `{`), of at most MAX_OBSERVATION_BYTES."""
    if len(data) > MAX_OBSERVATION_BYTES:
        raise DecodeError(oversized_observation(len(data)))
    msg = _envelope(data, "observation", text=looks_like_json(data))
    step = _field(msg, "step", int, "observation")
    if step < 0:
        raise DecodeError("observation.step: must be >= 0")
    t = _field(msg, "t", (int, float), "observation")
    if not np.isfinite(t):
        raise DecodeError("observation.t: not finite")
    x = _array(msg, "x", "observation", (players, 4), missing_ok=(2, 3))
    reset = _field(msg, "reset", bool, "observation", optional=True) or False
    ids = _field(msg, "ids", list, "observation", optional=True)
    if ids is not None:
        if len(ids) != x.shape[0] or any(not isinstance(i, str) or not 0 < len(i) <= MAX_ID_CHARS for i in ids):
            raise DecodeError(f"observation.ids: need one id (a string of 1 to {MAX_ID_CHARS} characters) per row of x")
        if len(set(ids)) != len(ids):
            raise DecodeError("observation.ids: an id appears twice")
        ids = tuple(ids)
    std = _array(msg, "position_std", "observation", (x.shape[0],), optional=True)
    if std is not None and (np.any(std < 0.0) or np.any(std > MAX_POSITION_STD_M)):
        raise DecodeError(f"observation.position_std: need 0 to {MAX_POSITION_STD_M} m a row")
    return Observation(_field(msg, "scene", str, "observation"), step, float(t), x, reset, ids, std)


def oversized_observation(size: int) -> str:
    """The refusal of an observation of `size` bytes, more than MAX_OBSERVATION_BYTES."""
    return f"observation: {size} bytes, more than the {MAX_OBSERVATION_BYTES} an observation may have"


@dataclass(frozen=True)
class Control:
    """The robot's control u (2,) to apply after observation `step`, and its plan X (N, 4)."""

    scene: str
    step: int
    u: np.ndarray
    plan: np.ndarray


def control_map(c: Control) -> dict:
    return {"v": PROTOCOL_VERSION, "kind": "control", "scene": c.scene, "step": c.step,
            "u": np.asarray(c.u, float), "plan": np.asarray(c.plan, float)}


def encode_control(c: Control, fmt: str = "msgpack") -> bytes:
    return encode_as(control_map(c), fmt)


def decode_control(data: bytes) -> Control:
    """A control in MessagePack or JSON."""
    msg = _envelope(data, "control", text=looks_like_json(data))
    return Control(_field(msg, "scene", str, "control"), _field(msg, "step", int, "control"),
                   _array(msg, "u", "control", (2,)), _array(msg, "plan", "control", (None, 4)))
