"""MessagePack encoding with numpy arrays as {"__nd__": 1, "dtype", "shape", "data": bytes}, and
the JSON form of the same messages (arrays as nested lists, NaN as null) for clients that read
JSON only."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np

_DTYPES = {"<f8", "<f4", "<i8", "<i4", "|b1", "|u1"}
# the formats a reader may ask for, and the Zenoh encoding each put and reply carries
ENCODINGS = {"msgpack": "application/msgpack", "json": "application/json"}


class DecodeError(ValueError):
    """A message that cannot be decoded; the text says what is wrong."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = obj if obj.flags.c_contiguous else obj.copy(order="C")
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        dt = arr.dtype.str
        if dt not in _DTYPES:
            raise TypeError(f"cannot encode arrays of dtype {dt}")
        return {"__nd__": 1, "dtype": dt, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(d: dict):
    if d.get("__nd__") == 1:
        dt, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
        if dt not in _DTYPES:
            raise DecodeError(f"array: unsupported dtype {dt!r}")
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise DecodeError(f"array: bad shape {shape!r}")
        if not isinstance(data, bytes):
            raise DecodeError("array: data must be bytes")
        n = math.prod(shape) * np.dtype(dt).itemsize
        if len(data) != n:
            raise DecodeError(f"array: {len(data)} bytes for shape {shape} of {dt}, expected {n}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    return d


def looks_like_json(data: bytes) -> bool:
    """Whether a payload is JSON text: a MessagePack map never starts with `{` (that byte is
    the integer 123 there), a JSON object always does, after white space."""
    return data.lstrip(b" \t\r\n")[:1] == b"{"


def unpack_json(data: bytes):
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except DecodeError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DecodeError(f"not a JSON message: {exc}") from None


def _no_constant(name: str):
    raise DecodeError(f"JSON: {name} is not a number this protocol takes")


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes):
    try:
        return msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=True)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise DecodeError(f"not a MessagePack message: {type(exc).__name__}: {exc}") from None


def plain(obj):
    """`obj` with arrays as nested lists and non-finite floats as None: what JSON can hold."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def pack_json(obj) -> bytes:
    return json.dumps(plain(obj), allow_nan=False, separators=(",", ":")).encode()


def encode_as(obj, fmt: str) -> bytes:
    """`obj` in format `fmt` (a key of ENCODINGS)."""
    if fmt == "msgpack":
        return pack(obj)
    if fmt == "json":
        return pack_json(obj)
    raise ValueError(f"format {fmt!r}: one of {sorted(ENCODINGS)}")


def unpack_any(data: bytes):
    """A message in either format: JSON if it starts with `{`, else MessagePack."""
    return unpack_json(data) if looks_like_json(data) else unpack(data)
