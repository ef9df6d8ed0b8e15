"""The game's description (`GameSpec`) and the solver's options as plain maps."""

from __future__ import annotations

from dataclasses import fields
from functools import lru_cache

import numpy as np

from ..game import Bounds, CostWeights, GameSpec, InvalidGame, Road, Step
from ..solution import SolverOptions

from ..codec import DecodeError, pack, unpack

from .wire import LIMITS, _strict


def spec_to_wire(spec: GameSpec) -> dict:
    r = spec.road
    return {
        "radii": list(spec.radii), "n_knots": spec.n_knots, "dt": spec.dt,
        "road": {"y_base": r.y_base, "y_max": r.y_max, "lane_width": r.lane_width,
                 "steps": [[s.x_start, s.x_end, s.height] for s in r.steps]},
        "weights": {"q": list(spec.weights.q), "q_terminal": list(spec.weights.q_terminal),
                    "r": list(spec.weights.r), "eta": spec.weights.eta,
                    "lateral_scale": spec.weights.lateral_scale},
        "bounds": {f.name: getattr(spec.bounds, f.name) for f in fields(Bounds)},
        "recovery_knots": spec.recovery_knots,
        "lane_weights": list(spec.lane_weights),
        "road_margins": list(spec.road_margins),
    }


def _floats(v, where, n=None):
    if not isinstance(v, (list, tuple)) or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise DecodeError(f"{where}: expected a list of numbers")
    if n is not None and len(v) != n:
        raise DecodeError(f"{where}: expected {n} numbers, got {len(v)}")
    if not all(np.isfinite(x) for x in v):
        raise DecodeError(f"{where}: contains NaN or infinite values")
    return tuple(float(x) for x in v)


@lru_cache(maxsize=256)
def _spec_cached(key: bytes) -> GameSpec:
    return _spec_from_wire(unpack(key))


@lru_cache(maxsize=256)
def _options_cached(key: bytes) -> SolverOptions:
    return SolverOptions.from_mapping(unpack(key))


def spec_from_wire(d) -> GameSpec:
    """Decode and validate a spec map; the games of a batch share their spec, so the result
    of each distinct map is cached (GameSpec is immutable)."""
    if not isinstance(d, dict):
        raise DecodeError("spec: expected a map")
    # the cache key is the map's own MessagePack: one C call, and unlike a key built on
    # equality it keeps 1, 1.0 and True apart, so a cached map never admits a wrong type
    return _spec_cached(pack(d))


def _spec_from_wire(d) -> GameSpec:
    _strict(GameSpec, d, "spec")
    try:
        road = _strict(Road, d["road"], "spec.road")
        raw_steps = road.get("steps", [])
        if not isinstance(raw_steps, list) or len(raw_steps) > LIMITS.max_road_steps:
            raise DecodeError(f"spec.road.steps: expected a list of at most {LIMITS.max_road_steps} steps")
        steps = tuple(Step(*_floats(s, "spec.road.steps[]", 3)) for s in raw_steps)
        w = _strict(CostWeights, d.get("weights", {}), "spec.weights")
        b = _strict(Bounds, d.get("bounds", {}), "spec.bounds")
        weights = CostWeights(
            q=_floats(w.get("q", CostWeights.q), "spec.weights.q", 3),
            q_terminal=_floats(w.get("q_terminal", CostWeights.q_terminal), "spec.weights.q_terminal", 3),
            r=_floats(w.get("r", CostWeights.r), "spec.weights.r", 2),
            eta=_floats([w.get("eta", CostWeights.eta)], "spec.weights.eta", 1)[0],
            lateral_scale=_floats([w.get("lateral_scale", CostWeights.lateral_scale)], "spec.weights.lateral_scale", 1)[0],
        )
        bounds = Bounds(**{k: _floats([v], f"spec.bounds.{k}", 1)[0] for k, v in b.items()})
        n_knots = d.get("n_knots", 21)
        if isinstance(n_knots, bool) or not isinstance(n_knots, int) or not 2 <= n_knots <= LIMITS.max_knots:
            raise DecodeError(f"spec.n_knots: expected an integer from 2 to {LIMITS.max_knots}")
        if not isinstance(d["radii"], list) or not 1 <= len(d["radii"]) <= LIMITS.max_players:
            raise DecodeError(f"spec.radii: expected 1 to {LIMITS.max_players} players")
        recovery = d.get("recovery_knots", GameSpec.recovery_knots)
        if isinstance(recovery, bool) or not isinstance(recovery, int):
            raise DecodeError("spec.recovery_knots: expected an integer")
        return GameSpec(
            radii=_floats(d["radii"], "spec.radii"),
            road=Road(y_base=_floats([road["y_base"]], "spec.road.y_base", 1)[0],
                      y_max=_floats([road["y_max"]], "spec.road.y_max", 1)[0], steps=steps,
                      lane_width=_floats([road.get("lane_width", 3.6)], "spec.road.lane_width", 1)[0]),
            n_knots=n_knots, dt=_floats([d.get("dt", 0.15)], "spec.dt", 1)[0], weights=weights, bounds=bounds,
            recovery_knots=recovery,
            lane_weights=_floats(d.get("lane_weights", []), "spec.lane_weights"),
            road_margins=_floats(d.get("road_margins", []), "spec.road_margins"),
        )
    except KeyError as exc:
        raise DecodeError(f"spec: missing field {exc.args[0]!r}") from None
    except InvalidGame as exc:
        raise DecodeError(f"spec: {exc}") from None
