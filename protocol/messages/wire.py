"""What every message shares: the version, the limits of a request, and the checked reading of
fields (types, shapes, finiteness), each failure a `DecodeError` naming the field."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


from ..codec import DecodeError, unpack, unpack_json



PROTOCOL_VERSION = 1
BELIEF_SCHEMA = "lucidgames.belief/1"
STATUS_SCHEMA = "lucidgames.status/1"
MAX_ID_CHARS = 64  # a vehicle's, a game's or a batch's id at most


@dataclass(frozen=True)
class RequestLimits:
    """What a worker takes in one solve request; anything past them is refused with a reply
    naming the limit (a request 65 KB long can otherwise ask for gigabytes and hours)."""

    max_bytes: int = 4 << 20
    max_games: int = 16
    max_players: int = 8
    max_knots: int = 61
    max_road_steps: int = 16
    max_keep_out: int = 32  # regions per game
    max_iterations: int = 200  # of the SQP
    max_qp_iterations: int = 500
    min_tolerance: float = 1e-12  # no tolerance finer than this
    max_time_s: float = 10.0  # a game's wall-time budget (SolverOptions.time_limit_s)


LIMITS = RequestLimits()
# an observation's payload at most: thousands of vehicles' rows as JSON, never the megabytes that
# would stall the coordinator while they are copied and parsed
MAX_OBSERVATION_BYTES = 1 << 20
# a worker's error reply to a solve request it cannot decode starts with this; any other
# error reply on a solve key (a timeout, say) did not come from a worker's judgement
REFUSAL_PREFIX = "bad solve request: "
# a worker's error reply to a request it has no room to queue: worth sending elsewhere
BUSY_PREFIX = "busy: "


def _float(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DecodeError(f"{where}: expected a number, got {type(v).__name__}")
    return float(v)


def _field(d: dict, name: str, types, where: str, optional: bool = False):
    if name not in d:
        if optional:
            return None
        raise DecodeError(f"{where}: missing field {name!r}")
    v = d[name]
    if optional and v is None:
        return None
    if not isinstance(v, types) or (isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,))):
        raise DecodeError(f"{where}.{name}: expected {types}, got {type(v).__name__}")
    return v


def _plain_array(v, where: str) -> np.ndarray:
    """A nested list of numbers (what a client in any language sends) as a float array."""
    if _has_bool(v):
        raise DecodeError(f"{where}: expected numbers, got a boolean")
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"{where}: not a rectangular list of numbers ({exc})") from None


def _has_bool(v) -> bool:
    return isinstance(v, bool) or (isinstance(v, list) and any(_has_bool(e) for e in v))


def _array(d: dict, name: str, where: str, shape: tuple, optional: bool = False,
           missing_ok: tuple[int, ...] = ()) -> np.ndarray | None:
    """The array `name` of `shape` (None: any length), every value finite but NaN (JSON's null)
    in the last axis' `missing_ok` columns, which a sender did not measure."""
    v = _field(d, name, (np.ndarray, list), where, optional)
    if v is None:
        return None
    if isinstance(v, list):
        if not v and len(shape) > 1 and all(s is not None for s in shape[1:]):
            v = np.zeros((0,) + tuple(shape[1:]))  # JSON's [] keeps no shape: an empty stack of known rows
        else:
            v = _plain_array(v, f"{where}.{name}")
    if v.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, v.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DecodeError(f"{where}.{name}: shape {tuple(v.shape)}, expected {want}")
    if v.dtype.kind != "f":
        raise DecodeError(f"{where}.{name}: expected a float array, got {v.dtype}")
    known = np.isfinite(v)
    if missing_ok:
        known[..., list(missing_ok)] |= np.isnan(v[..., list(missing_ok)])
    if not np.all(known):
        raise DecodeError(f"{where}.{name}: contains NaN or infinite values" +
                          (f" (NaN or null only in columns {list(missing_ok)}: not measured)" if missing_ok else ""))
    return v.astype(np.float64)


def _envelope(data: bytes, kind: str, text: bool = False) -> dict:
    """A message's map, checked for version and kind (`text`: the payload is JSON)."""
    msg = unpack_json(data) if text else unpack(data)
    if not isinstance(msg, dict):
        raise DecodeError(f"{kind}: expected a map, got {type(msg).__name__}")
    v = msg.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:  # True == 1 in Python, but is no version
        raise DecodeError(f"{kind}: protocol version {v!r} not supported (this peer speaks {PROTOCOL_VERSION})")
    if msg.get("kind") != kind:
        raise DecodeError(f"expected a {kind!r} message, got kind {msg.get('kind')!r}")
    return msg


def _strict(cls, d, where):
    if not isinstance(d, dict):
        raise DecodeError(f"{where}: expected a map")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise DecodeError(f"{where}: unknown field(s) {unknown}")
    return d
