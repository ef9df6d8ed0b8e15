"""Games iterated together in lock-step: one SQP iteration of every game a round, the games of
one problem shape and options sharing the round's vectorised linearisation."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from . import potential
from .sqp import SQP, kkt_residuals
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.solution import GameSolution, SolverOptions, SolveStatus

_ANY_TIME = SolverOptions().time_limit_s  # the time limit in a Lockstep group's key


class _GroupKey:
    """A group's key with its hash computed once: a round looks its groups up several times,
    and hashing a GameSpec walks all its fields."""

    __slots__ = ("key", "_hash")

    def __init__(self, key: tuple):
        self.key, self._hash = key, hash(key)

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other) -> bool:
        return isinstance(other, _GroupKey) and self._hash == other._hash and self.key == other.key


@lru_cache(maxsize=256)
def _any_time(options: SolverOptions) -> SolverOptions:
    """The options with the default time limit: a group's key (options are few and frozen, and a
    replace with its checks costs as much as a fifth of an iteration)."""
    return replace(options, time_limit_s=_ANY_TIME)


@dataclass
class _Entry:
    """A game in a `Lockstep`: its iterates, when its time is up, what its end is reported to."""

    sqp: "SQP"
    started: float  # time.perf_counter() [s] when it was added
    done: Callable[[GameSolution], None]
    error: Callable[[Exception], None] | None
    work: int  # players x knots: what an iteration of it costs, roughly

    @property
    def stop_at(self) -> float:
        # from its arrival: a budget is the sender's deadline, and a game that waited past it
        # (a step that has moved on) ends at its first turn instead of taking one
        return self.started + self.sqp.options.time_limit_s

    def status(self) -> SolveStatus | None:
        s = self.sqp
        if s.converged():
            return SolveStatus.SOLVED
        if s.iterations >= s.options.max_iterations:
            return SolveStatus.MAX_ITERATIONS
        return SolveStatus.TIME_LIMIT if time.perf_counter() >= self.stop_at else None


class Lockstep:
    """Games iterated together: each `round` takes one SQP iteration of every game, and the
    games of one problem shape and options share the round's linearisations (one vectorised
    pass, `potential.linearise_many`, instead of one per game, whose numpy overhead is most
    of a small game's linearisation). Games may join between rounds: a worker adds the
    requests that arrive while it solves, so that a slow game does not hold back the next
    ones. Every game's iterates, and so its solution, are those of its solve alone.

    With `limit`, at most that many games iterate at once and the others wait their turn in the
    order they came; a game with a budget (a time limit below the default: a deadline's) waits
    until fewer than `budgeted_limit` iterate, and with `work_limit` games join only while the
    players x knots of those iterating stay within it (one game always may), so that a round of
    large games stays as short as one of small ones. Each round shares the time between the games in
    it: without a deadline that costs nothing and saves the vectorised share, but with one for
    all of them it brings every game to its end late, where turns bring most of them in early.

    A game's `solve_time_s` is the wall time from when it was added to its end, its wait and
    the other games' iterations in between included (what its answer took); its time limit runs
    from when it was added too. When a round raises (a solver bug), each game of that group
    goes to its `error` callback, or the exception propagates if it has none."""

    def __init__(self, limit: int | None = None, budgeted_limit: int | None = None, work_limit: int | None = None):
        if any(n is not None and n < 1 for n in (limit, budgeted_limit, work_limit)):
            raise ValueError(f"Lockstep: limits must be at least 1, got {limit}, {budgeted_limit} and {work_limit}")
        self.limit, self.budgeted_limit, self.work_limit = limit, budgeted_limit, work_limit
        self._groups: dict = {}  # (stack key, options) -> games iterating
        self._waiting: deque = deque()  # (key, game) waiting for a turn

    def __len__(self) -> int:
        return len(self._waiting) + sum(map(len, self._groups.values()))

    def add(self, problem: GameProblem, warm_start, options: SolverOptions, warm_duals,
            done: Callable[[GameSolution], None], error: Callable[[Exception], None] | None = None) -> None:
        """A game to iterate from the next round it has a turn in; ValueError for a warm start
        that does not fit."""
        entry = _Entry(SQP(problem, options, warm_start, warm_duals), time.perf_counter(), done, error,
                       problem.spec.n_players * problem.spec.n_knots)
        # each game keeps its own time limit: games that differ only in theirs (a deadline's
        # budgets, computed game by game) iterate together
        key = _GroupKey((potential.stack_key(problem), _any_time(options)))
        self._waiting.append((key, entry))

    def round(self) -> None:
        iterating, joining = sum(map(len, self._groups.values())), {}
        work = 0 if self.work_limit is None else sum(e.work for g in self._groups.values() for e in g)
        while self._waiting:
            first = self._waiting[0][1]
            budgeted = first.sqp.options.time_limit_s < _ANY_TIME
            cap = self.budgeted_limit if budgeted and self.budgeted_limit is not None else self.limit
            if cap is not None and iterating >= cap:
                break
            if self.work_limit is not None and iterating and work + first.work > self.work_limit:
                break
            key, entry = self._waiting.popleft()
            joining.setdefault(key, []).append(entry)
            iterating += 1
            work += entry.work
        for key in list(set(self._groups) | set(joining)):
            games, new = self._groups.pop(key, []), joining.get(key, [])
            group = games + new
            try:
                going = _round(games, new)
            except Exception as exc:
                if any(e.error is None for e in group):
                    raise
                for e in group:
                    e.error(exc)
                continue
            if going:
                self._groups[key] = going


def _round(games: list[_Entry], joining: list[_Entry]) -> list[_Entry]:
    """One iteration of each game of a group (the joining ones get their first model and are
    checked first); returns the games still going, after the others' ends are reported."""
    ended: list = []
    _model([e.sqp for e in joining])
    _sort_out(joining, games, ended)
    o = games[0].sqp.options if games else None
    dirs = []
    for e in games:
        dr = e.sqp.direction()
        if dr is None:
            ended.append((e, SolveStatus.QP_FAILED))
        else:
            dirs.append((e, dr))
    # near the solution an exact step is judged by the KKT residual at its end point
    tried = [(e, dr) for e, dr in dirs if dr.exact and o.local_acceptance < 1.0]
    lins = _linearisations([e.sqp for e, _ in tried], [(e.sqp.z + dr.d, dr.y, dr.mu) for e, dr in tried])
    trials = {id(e): (lin, kkt_residuals(lin, dr.y, dr.mu)) for (e, dr), lin in zip(tried, lins)}
    relinearise, stepped = [], []
    for e, dr in dirs:
        step = e.sqp.accept(dr, trials.get(id(e)))
        if step is None:
            ended.append((e, SolveStatus.LINE_SEARCH_FAILED))
            continue
        if e.sqp.advance(dr, *step):
            relinearise.append(e)
        stepped.append(e)
    _model([e.sqp for e in relinearise])
    going: list = []
    _sort_out(stepped, going, ended)
    for e, st in ended:
        e.done(e.sqp.solution(st, time.perf_counter() - e.started))
    return going


def _sort_out(entries: list[_Entry], going: list, ended: list) -> None:
    """Each game to `going`, or with its status to `ended` when it has one."""
    for e in entries:
        st = e.status()
        if st is None:
            going.append(e)
        else:
            ended.append((e, st))


def _linearisations(sqps: list["SQP"], points) -> list[potential.Linearisation]:
    """The linearisations of games of one group at their points (z, y, mu), in one pass."""
    if not sqps:
        return []
    o = sqps[0].options
    if len(sqps) == 1:  # a game alone: its own stack, no copies
        (z, y, mu), = points
        return potential.linearise_many([sqps[0].problem], z[None], y[None], mu[None], o.hessian_floor,
                                        o.augmentation, sqps[0].stack)
    Z, Y, MU = (np.stack(a) for a in zip(*points))
    return potential.linearise_many([s.problem for s in sqps], Z, Y, MU, o.hessian_floor, o.augmentation)


def _model(sqps: list["SQP"]) -> None:
    """The model of each game at its iterate."""
    for s, lin in zip(sqps, _linearisations(sqps, [(s.z, s.y, s.mu) for s in sqps])):
        s.set_model(lin)
