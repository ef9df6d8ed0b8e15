"""The pool's messages: a solve request of games and a worker's reply of results."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..game import GameProblem, InvalidGame, KeepOut
from ..solution import GameSolution, SolverOptions

from ..codec import DecodeError, pack

from .wire import PROTOCOL_VERSION, MAX_ID_CHARS, LIMITS, _field, _array, _envelope
from .spec import _options_cached, spec_from_wire, spec_to_wire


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


def _count(r: dict, name: str, where: str) -> int:
    """A reply's count field: absent is 0, anything but a non-negative integer is refused."""
    v = r.get(name, 0)
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise DecodeError(f"{where}.{name}: expected a non-negative integer, got {type(v).__name__}")
    return v


def _number(r: dict, name: str, default: float, where: str) -> float:
    """A reply's number field (an int or float; NaN and infinities stand); absent is `default`."""
    v = r.get(name, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DecodeError(f"{where}.{name}: expected a number, got {type(v).__name__}")
    return float(v)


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
        error = _field(r, "error", str, where, optional=True)
        out.append(GameResult(
            id=_field(r, "id", str, where), status=_field(r, "status", str, where), X=X, U=U,
            iterations=_count(r, "iterations", where), solve_time_s=_number(r, "solve_time_s", 0.0, where),
            max_violation=_number(r, "max_violation", np.nan, where),
            min_clearance_m=_number(r, "min_clearance_m", np.nan, where),
            error=error, dual_dynamics=arrays["dual_dynamics"], dual_inequality=arrays["dual_inequality"],
            potential=_number(r, "potential", np.nan, where),
        ))
    worker = msg.get("worker", "?")
    if not isinstance(worker, str):
        raise DecodeError("solve_reply.worker: expected a string")
    return SolveReply(_field(msg, "batch", str, "solve_reply"), worker, tuple(out))
