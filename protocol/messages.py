"""The wire contract: versioned messages, encoded with `protocol.codec`.

Every message is a MessagePack map with `v` (protocol version) and `kind`. New fields get
defaults so that older peers' messages still decode; a different major version is refused.
Decoding validates types, shapes and finiteness and raises `DecodeError` naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

from .game import Bounds, CostWeights, GameProblem, GameSpec, InvalidGame, KeepOut, Road, Step
from .solution import GameSolution, SolverOptions

from .codec import DecodeError, looks_like_json, pack, unpack, unpack_json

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


def _array(d: dict, name: str, where: str, shape: tuple, optional: bool = False) -> np.ndarray | None:
    v = _field(d, name, (np.ndarray, list), where, optional)
    if v is None:
        return None
    if isinstance(v, list):
        v = _plain_array(v, f"{where}.{name}")
    if v.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, v.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DecodeError(f"{where}.{name}: shape {tuple(v.shape)}, expected {want}")
    if v.dtype.kind != "f":
        raise DecodeError(f"{where}.{name}: expected a float array, got {v.dtype}")
    if not np.all(np.isfinite(v)):
        raise DecodeError(f"{where}.{name}: contains NaN or infinite values")
    return v.astype(np.float64)


def _envelope(data: bytes, kind: str, text: bool = False) -> dict:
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


# --- game spec <-> plain map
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
        )
    except KeyError as exc:
        raise DecodeError(f"spec: missing field {exc.args[0]!r}") from None
    except InvalidGame as exc:
        raise DecodeError(f"spec: {exc}") from None


# --- solve request / reply
@dataclass(frozen=True)
class GameJob:
    """One game of a solve request: an id unique within the batch, the problem, an optional
    warm start (X (M, N, 4), U (M, N-1, 2)) and solver options."""

    id: str
    problem: GameProblem
    warm_start: tuple[np.ndarray, np.ndarray] | None = None
    options: SolverOptions = SolverOptions()
    warm_duals: tuple[np.ndarray, np.ndarray] | None = None  # y (M, N-1, 4), mu (n_in,)


@dataclass(frozen=True)
class SolveRequest:
    """A request's games; an urgent one is served before the worker's other games (a plan the
    robot waits for, among the estimator's games)."""

    batch: str
    games: tuple[GameJob, ...]
    urgent: bool = False


def job_to_wire(job: GameJob) -> dict:
    pb = job.problem
    ko = pb.keep_out
    return {
        "id": job.id, "spec": spec_to_wire(pb.spec), "x0": pb.x0, "theta": pb.theta,
        "warm_X": None if job.warm_start is None else np.asarray(job.warm_start[0], float),
        "warm_U": None if job.warm_start is None else np.asarray(job.warm_start[1], float),
        "keep_out": None if ko is None else {"player": ko.player, "centers": ko.centers, "shapes": ko.shapes},
        "options": job.options.to_mapping(changed_only=True),
        "warm_y": None if job.warm_duals is None else np.asarray(job.warm_duals[0], float),
        "warm_mu": None if job.warm_duals is None else np.asarray(job.warm_duals[1], float),
    }


def encode_solve_request(req: SolveRequest) -> bytes:
    msg = {"v": PROTOCOL_VERSION, "kind": "solve_request", "batch": req.batch,
           "games": [job_to_wire(g) for g in req.games]}
    if req.urgent:  # absent means not urgent: a worker that does not know the field ignores it
        msg["urgent"] = True
    return pack(msg)


def _job_from_wire(g, i: int) -> GameJob:
    where = f"games[{i}]"
    if not isinstance(g, dict):
        raise DecodeError(f"{where}: expected a map")
    allowed = {"id", "spec", "x0", "theta", "warm_X", "warm_U", "keep_out", "options", "warm_y", "warm_mu"}
    unknown = sorted(set(g) - allowed)
    if unknown:
        raise DecodeError(f"{where}: unknown field(s) {unknown}")
    gid = _bounded_id(_field(g, "id", str, where), f"{where}.id")
    spec = spec_from_wire(_field(g, "spec", dict, where))
    M, N = spec.n_players, spec.n_knots
    x0 = _array(g, "x0", where, (M, 4))
    theta = _array(g, "theta", where, (M, 3))
    wx = _array(g, "warm_X", where, (M, N, 4), optional=True)
    wu = _array(g, "warm_U", where, (M, N - 1, 2), optional=True)
    if (wx is None) != (wu is None):
        raise DecodeError(f"{where}: warm_X and warm_U go together")
    wy = _array(g, "warm_y", where, (M, N - 1, 4), optional=True)
    wmu = _array(g, "warm_mu", where, (None,), optional=True)
    if (wy is None) != (wmu is None):
        raise DecodeError(f"{where}: warm_y and warm_mu go together")
    ko = _field(g, "keep_out", dict, where, optional=True)
    try:
        keep = None
        if ko is not None:
            player = _field(ko, "player", int, where + ".keep_out")
            keep = KeepOut(player, _array(ko, "centers", where + ".keep_out", (None, N - 1, 2)),
                           _array(ko, "shapes", where + ".keep_out", (None, N - 1, 2, 2)))
            if keep.centers.shape[0] > LIMITS.max_keep_out:
                raise DecodeError(f"{where}.keep_out: more than {LIMITS.max_keep_out} regions")
        problem = GameProblem(spec, x0, theta, keep)
        opts = _field(g, "options", dict, where, optional=True) or {}
        options = _bounded_options(_options_cached(pack(opts)), f"{where}.options")
    except (InvalidGame, ValueError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError(f"{where} ({gid}): {exc}") from None
    return GameJob(gid, problem, None if wx is None else (wx, wu), options, None if wy is None else (wy, wmu))


def _bounded_id(v: str, where: str) -> str:
    if not 0 < len(v) <= MAX_ID_CHARS:
        raise DecodeError(f"{where}: an id of 1 to {MAX_ID_CHARS} characters, got {len(v)}")
    return v


def _bounded_options(o: SolverOptions, where: str) -> SolverOptions:
    L = LIMITS
    if o.max_iterations > L.max_iterations or o.qp_max_iterations > L.max_qp_iterations:
        raise DecodeError(f"{where}: at most {L.max_iterations} SQP and {L.max_qp_iterations} QP iterations")
    if o.time_limit_s > L.max_time_s:
        raise DecodeError(f"{where}: time_limit_s at most {L.max_time_s:g} s")
    tols = {"tol_stationarity": o.tol_stationarity, "tol_feasibility": o.tol_feasibility,
            "tol_complementarity": o.tol_complementarity, "qp_tolerance": o.qp_tolerance}
    fine = sorted(k for k, v in tols.items() if v < L.min_tolerance)
    if fine:
        raise DecodeError(f"{where}: {fine} finer than {L.min_tolerance:g}")
    return o


def oversized_request(size: int) -> str | None:
    """Why a solve request of `size` bytes is too big to read, or None."""
    return f"solve_request: {size} bytes, more than {LIMITS.max_bytes}" if size > LIMITS.max_bytes else None


def decode_solve_request(data: bytes) -> SolveRequest:
    too_big = oversized_request(len(data))
    if too_big:
        raise DecodeError(too_big)
    msg = _envelope(data, "solve_request")
    batch = _bounded_id(_field(msg, "batch", str, "solve_request"), "solve_request.batch")
    games = _field(msg, "games", list, "solve_request")
    if not games:
        raise DecodeError("solve_request.games: empty")
    if len(games) > LIMITS.max_games:
        raise DecodeError(f"solve_request.games: {len(games)} games, more than {LIMITS.max_games} in one request")
    urgent = msg.get("urgent", False)
    if type(urgent) is not bool:
        raise DecodeError(f"solve_request.urgent: expected true or false, got {urgent!r}")
    jobs = tuple(_job_from_wire(g, i) for i, g in enumerate(games))
    ids = [j.id for j in jobs]
    if len(set(ids)) != len(ids):
        raise DecodeError("solve_request.games: duplicate game ids")
    return SolveRequest(batch, jobs, urgent)


@dataclass(frozen=True)
class GameResult:
    """The reply for one game: a solution summary, or an error message (solution None)."""

    id: str
    status: str
    X: np.ndarray | None = None  # (M, N, 4)
    U: np.ndarray | None = None  # (M, N-1, 2)
    iterations: int = 0
    solve_time_s: float = 0.0
    max_violation: float = float("nan")
    min_clearance_m: float = float("nan")
    error: str | None = None
    dual_dynamics: np.ndarray | None = None  # (M, N-1, 4)
    dual_inequality: np.ndarray | None = None  # (n_in,)
    # the potential's value at the solution: of two equilibria of one game, the lower is
    # the potential's better local minimum (NaN from a peer that does not send it)
    potential: float = float("nan")

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    @classmethod
    def from_solution(cls, gid: str, sol: GameSolution) -> "GameResult":
        return cls(gid, sol.status.value, sol.X, sol.U, sol.iterations, sol.solve_time_s,
                   sol.max_violation, sol.min_clearance_m, None, sol.dual_dynamics, sol.dual_inequality,
                   float(sol.potential))


@dataclass(frozen=True)
class SolveReply:
    """Results of games of one request. A worker may answer a request of several games
    with one reply each as they are solved (all on its solve key, so a get must ask for no
    consolidation) or with one reply for all; a querier takes either."""

    batch: str
    worker: str
    results: tuple[GameResult, ...]


def encode_solve_reply(rep: SolveReply) -> bytes:
    return pack({"v": PROTOCOL_VERSION, "kind": "solve_reply", "batch": rep.batch, "worker": rep.worker,
                 "results": [{f.name: getattr(r, f.name) for f in fields(GameResult)} for r in rep.results]})


def decode_solve_reply(data: bytes) -> SolveReply:
    msg = _envelope(data, "solve_reply")
    out = []
    for i, r in enumerate(_field(msg, "results", list, "solve_reply")):
        where = f"solve_reply.results[{i}]"
        if not isinstance(r, dict):
            raise DecodeError(f"{where}: expected a map")
        arrays = {k: r.get(k) for k in ("X", "U", "dual_dynamics", "dual_inequality")}
        if any(v is not None and not isinstance(v, np.ndarray) for v in arrays.values()):
            raise DecodeError(f"{where}: X, U and the duals must be arrays")
        X, U = arrays["X"], arrays["U"]
        out.append(GameResult(
            id=_field(r, "id", str, where), status=_field(r, "status", str, where), X=X, U=U,
            iterations=int(r.get("iterations", 0)), solve_time_s=float(r.get("solve_time_s", 0.0)),
            max_violation=float(r.get("max_violation", np.nan)), min_clearance_m=float(r.get("min_clearance_m", np.nan)),
            error=r.get("error"), dual_dynamics=arrays["dual_dynamics"], dual_inequality=arrays["dual_inequality"],
            potential=_float(r.get("potential", np.nan), f"{where}.potential"),
        ))
    return SolveReply(_field(msg, "batch", str, "solve_reply"), str(msg.get("worker", "?")), tuple(out))


# --- observation, control, prediction, belief
@dataclass(frozen=True)
class Observation:
    """The observed joint state x (M, 4) at step `step`, time t [s]; player 0 is the robot."""

    scene: str
    step: int
    t: float
    x: np.ndarray
    # the scene starts anew with this observation: belief, plans and step and time counters
    reset: bool = False
    ids: tuple[str, ...] | None = None  # (M,) the vehicles' ids, row by row; None: the rows are fixed


def encode_observation(o: Observation) -> bytes:
    msg = {"v": PROTOCOL_VERSION, "kind": "observation", "scene": o.scene, "step": o.step, "t": o.t,
           "x": np.asarray(o.x, float)}
    if o.reset:
        msg["reset"] = True
    if o.ids is not None:
        msg["ids"] = list(o.ids)
    return pack(msg)


def decode_observation(data: bytes, players: int | None = None) -> Observation:
    """An observation in MessagePack (x as an array map or a plain nested list) or in JSON (a
    payload that starts with `{`)."""
    msg = _envelope(data, "observation", text=looks_like_json(data))
    step = _field(msg, "step", int, "observation")
    if step < 0:
        raise DecodeError("observation.step: must be >= 0")
    t = _field(msg, "t", (int, float), "observation")
    if not np.isfinite(t):
        raise DecodeError("observation.t: not finite")
    x = _array(msg, "x", "observation", (players, 4))
    reset = _field(msg, "reset", bool, "observation", optional=True) or False
    ids = _field(msg, "ids", list, "observation", optional=True)
    if ids is not None:
        if len(ids) != x.shape[0] or any(not isinstance(i, str) or not 0 < len(i) <= MAX_ID_CHARS for i in ids):
            raise DecodeError(f"observation.ids: need one id (a string of 1 to {MAX_ID_CHARS} characters) per row of x")
        if len(set(ids)) != len(ids):
            raise DecodeError("observation.ids: an id appears twice")
        ids = tuple(ids)
    return Observation(_field(msg, "scene", str, "observation"), step, float(t), x, reset, ids)


@dataclass(frozen=True)
class Control:
    """The robot's control u (2,) to apply after observation `step`, and its plan X (N, 4)."""

    scene: str
    step: int
    u: np.ndarray
    plan: np.ndarray


def encode_control(c: Control) -> bytes:
    return pack({"v": PROTOCOL_VERSION, "kind": "control", "scene": c.scene, "step": c.step,
                 "u": np.asarray(c.u, float), "plan": np.asarray(c.plan, float)})


def decode_control(data: bytes) -> Control:
    msg = _envelope(data, "control")
    return Control(_field(msg, "scene", str, "control"), _field(msg, "step", int, "control"),
                   _array(msg, "u", "control", (2,)), _array(msg, "plan", "control", (None, 4)))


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
