"""Sequential quadratic programming on the weighted-potential problem.

Each iteration linearises dynamics and constraints, takes the exact Lagrangian Hessian near
the solution (optionally with the concave curvature of the pair terms and keep-out rows
damped: `pair_curvature`) and one convexified per (player, knot) block far from it, solves
the QP with Clarabel's interior-point method (direct sparse API, one persistent solver per
problem shape whose data are updated in place, to a tolerance that follows the KKT
residual), and globalises with a backtracking line search on the l1 exact-penalty merit
function; near the solution a full exact step that cuts the KKT residual is taken as it is.
An exact-model QP whose active set the current multipliers predict is solved as one linear
system instead, taken only once it is proved to be the QP's solution (`active_set`);
otherwise Clarabel solves it."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import clarabel
import numpy as np
from scipy import sparse

from . import dynamics, potential
from .active_set import ActiveSetKKT, predicted_active
from lucidgames.protocol.game import GameProblem, check_trajectories
from lucidgames.protocol.solution import GameSolution, SolverOptions, SolveStatus

_QP_OK = {"Solved", "AlmostSolved"}
_ANY_TIME = SolverOptions().time_limit_s  # the time limit in a Lockstep group's key
_MAX_BACKOFF = 8  # iterations without the exact model after repeated failures of it
_QP_TOL_MAX = 1e-4  # loosest QP tolerance of an adaptive solve


class _QP:
    """A Clarabel solver whose sparsity pattern is fixed, set up once per problem shape and
    updated in place for every later QP. Equilibration is off: Clarabel would keep the
    scaling of its first data, so a result would depend on which games came before; without
    it a reused workspace gives bit-identical results to a fresh one (tested)."""

    def __init__(self, L: potential.Layout, pattern, options: SolverOptions):
        self.L, self.pattern = L, pattern
        self.cones = [clarabel.ZeroConeT(L.neq), clarabel.NonnegativeConeT(L.nin)]
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False
        s.input_sparse_dropzeros = False
        s.equilibrate_enable = False
        s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = options.qp_tolerance
        s.max_iter = options.qp_max_iterations
        # refinement costs a third of the solve; the SQP's line search absorbs the difference
        s.iterative_refinement_enable = options.qp_refinement
        self.settings = s
        self.tolerance = options.qp_tolerance
        self.solver = None
        self.P_idx, self.P_ptr, self.shape_P = pattern.indices, pattern.indptr, pattern.shape
        self.A_idx, self.A_ptr, self.shape_A = L.A.indices, L.A.indptr, L.A.shape

    def set_tolerance(self, tol: float) -> None:
        """Clarabel's gap and feasibility tolerances for the next solves."""
        if tol != self.tolerance:
            s = self.settings
            s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = self.tolerance = tol
            if self.solver is not None:
                self.solver.update(settings=s)

    def _run(self, P_data, q, A_data, b, r) -> "_QPResult":
        """Set up (first use, or after a failure) or update in place, solve; multipliers
        times the row scales r."""
        if self.solver is None:
            P = sparse.csc_matrix((P_data, self.P_idx, self.P_ptr), shape=self.shape_P)
            A = sparse.csc_matrix((A_data, self.A_idx, self.A_ptr), shape=self.shape_A)
            self.solver = clarabel.DefaultSolver(P, q, A, b, self.cones, self.settings)
        else:
            # Python lists cross into Clarabel in half the time numpy arrays take
            self.solver.update(P=P_data.tolist(), q=q.tolist(), A=A_data.tolist(), b=b.tolist())
        sol = self.solver.solve()
        if str(sol.status) not in _QP_OK:
            # a Clarabel solver that failed once goes on failing every QP it is updated
            # with: set up anew instead
            self.solver = None
        return _QPResult(str(sol.status), np.asarray(sol.x), r * np.asarray(sol.z), sol.iterations)

    def solve(self, H_data, q, A_vals, b) -> "_QPResult":
        L = self.L
        # each inequality row g + G d >= 0 divided by max(1, g): an equivalent QP in which
        # far-inactive rows (a car 30 m away) no longer set the interior point's scale
        r = np.ones(L.neq + L.nin)
        r[L.neq:] = 1.0 / np.maximum(1.0, b[L.neq:])
        return self._run(H_data, q, L.A.data(A_vals) * r[L.A.indices], r * b, r)


@dataclass(frozen=True)
class _QPResult:
    status: str  # Clarabel's
    x: np.ndarray
    z: np.ndarray  # multipliers of [c-rows ; g-rows (; elastic rows)]
    iterations: int

    @property
    def ok(self) -> bool:
        return self.status in _QP_OK


class _ElasticQP(_QP):
    """The QP with elastic slacks t >= 0 on the collision, road and keep-out rows,
    min ... + w sum(t) s.t. g + G d + t >= 0: always feasible, used when the plain QP is
    not (two cars too close to part within one step, say). The slack columns come last, so
    the CSC arrays are the plain ones with columns appended."""

    def __init__(self, L: potential.Layout, options: SolverOptions):
        super().__init__(L, L.H, options)
        nt = self.nt = L.nin - L.rows.bounds
        self.cones = [clarabel.ZeroConeT(L.neq), clarabel.NonnegativeConeT(L.nin + nt)]
        i = np.arange(nt)
        H, A = L.H, L.A
        self.P_idx = np.concatenate([H.indices, L.nz + i])
        self.P_ptr = np.concatenate([H.indptr, H.indptr[-1] + 1 + i])
        self.A_idx = np.concatenate([A.indices, np.stack([L.neq + i, L.neq + L.nin + i], 1).ravel()])
        self.A_ptr = np.concatenate([A.indptr, A.indptr[-1] + 2 * (1 + i)])
        self.shape_P = (L.nz + nt,) * 2
        self.shape_A = (L.neq + L.nin + nt, L.nz + nt)

    def solve_elastic(self, H_data, q, A_vals, b, weight):
        L, nt = self.L, self.nt
        return self._run(np.concatenate([H_data, np.zeros(nt)]), np.concatenate([q, np.full(nt, weight)]),
                         np.concatenate([L.A.data(A_vals), -np.ones(2 * nt)]), np.concatenate([b, np.zeros(nt)]), 1.0)


_WORKSPACES: dict = {}


def _workspaces(L: potential.Layout, options: SolverOptions) -> tuple[_QP, _QP, "_ElasticQP", ActiveSetKKT]:
    """The (exact, convex, elastic) QP workspaces of a problem shape and the active-set
    KKT system of the exact model; a cache of setup work only."""
    key = (L.M, L.N, L.K, L.ko_player, options.qp_tolerance, options.qp_max_iterations, options.qp_refinement)
    ws = _WORKSPACES.get(key)
    if ws is None:
        if len(_WORKSPACES) > 32:
            _WORKSPACES.clear()
        ws = _WORKSPACES[key] = (_QP(L, L.HJ, options), _QP(L, L.H, options), _ElasticQP(L, options),
                                ActiveSetKKT(L, L.HJ))
    return ws


def _violation(ev_c: np.ndarray, ev_g: np.ndarray) -> tuple[float, float]:
    """(l1 norm, inf norm) of the constraint violation."""
    neg = np.maximum(0.0, -ev_g)
    l1 = float(np.sum(np.abs(ev_c)) + np.sum(neg))
    linf = float(max(np.max(np.abs(ev_c), initial=0.0), np.max(neg, initial=0.0)))
    return l1, linf


def _kkt(lin: potential.Linearisation, y: np.ndarray, mu: np.ndarray) -> tuple[float, float, float]:
    """(stationarity, feasibility, complementarity) of the potential problem at a
    linearisation point with multipliers y, mu; stationarity relative to the cost
    gradient's scale, since QP round-off limits the absolute residual."""
    r = lin.grad + lin.transpose_times(np.concatenate([y, mu]))  # Jc^T y - G^T mu
    stat = float(np.max(np.abs(r))) / max(1.0, float(np.max(np.abs(lin.grad))))
    _, linf = _violation(lin.c, lin.g)
    comp = float(np.max(np.abs(mu * np.maximum(lin.g, 0.0)), initial=0.0))
    return stat, linf, comp


def initial_guess(problem: GameProblem) -> tuple[np.ndarray, np.ndarray]:
    """Cold start: zero controls rolled out from x0 (constant speed, straight)."""
    M, N = problem.spec.n_players, problem.spec.n_knots
    U = np.zeros((M, N - 1, 2))
    return dynamics.rollout(problem.x0, U, problem.spec.dt), U


def solve_game(
    problem: GameProblem,
    warm_start: tuple[np.ndarray, np.ndarray] | None = None,
    options: SolverOptions = SolverOptions(),
    warm_duals: tuple[np.ndarray, np.ndarray] | None = None,
) -> GameSolution:
    """Solve the game from a cold start or from a warm start (X (M, N, 4), U (M, N-1, 2)).

    The initial state of the warm start is replaced by problem.x0. Non-convergence is
    reported in the status, never raised.
    """
    return solve_games([problem], [warm_start], [options], [warm_duals])[0]


def solve_games(
    problems: Sequence[GameProblem],
    warm_starts: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    options: Sequence[SolverOptions] | None = None,
    warm_duals: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    on_solved: Callable[[int, GameSolution], None] | None = None,
) -> list[GameSolution]:
    """Solve several games, each as `solve_game` would, in lock-step (`Lockstep`).
    `on_solved(i, solution)` is called as game i ends, before the others have."""
    n = len(problems)
    warm_starts = [None] * n if warm_starts is None else list(warm_starts)
    options = [SolverOptions()] * n if options is None else list(options)
    warm_duals = [None] * n if warm_duals is None else list(warm_duals)
    if not len(warm_starts) == len(options) == len(warm_duals) == n:
        raise ValueError("solve_games: one warm start, options and warm duals (or None) per problem")
    out: list = [None] * n
    pool = Lockstep()

    def done(i: int, sol: GameSolution) -> None:
        if options[i].certify:
            from .certificates import certify

            sol = certify(problems[i], sol)
        out[i] = sol
        if on_solved is not None:
            on_solved(i, sol)

    for i in range(n):
        pool.add(problems[i], warm_starts[i], options[i], warm_duals[i], lambda sol, i=i: done(i, sol))
    while pool:
        pool.round()
    return out


@dataclass
class _Entry:
    """A game in a `Lockstep`: its iterates, when its time is up, what its end is reported to."""

    sqp: "_SQP"
    started: float  # time.perf_counter() [s] when it was added
    done: Callable[[GameSolution], None]
    error: Callable[[Exception], None] | None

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
    until fewer than `budgeted_limit` iterate. Each round shares the time between the games in
    it: without a deadline that costs nothing and saves the vectorised share, but with one for
    all of them it brings every game to its end late, where turns bring most of them in early.

    A game's `solve_time_s` is the wall time from when it was added to its end, its wait and
    the other games' iterations in between included (what its answer took); its time limit runs
    from when it was added too. When a round raises (a solver bug), each game of that group
    goes to its `error` callback, or the exception propagates if it has none."""

    def __init__(self, limit: int | None = None, budgeted_limit: int | None = None):
        if any(n is not None and n < 1 for n in (limit, budgeted_limit)):
            raise ValueError(f"Lockstep: limits must be at least 1, got {limit} and {budgeted_limit}")
        self.limit, self.budgeted_limit = limit, budgeted_limit
        self._groups: dict = {}  # (stack key, options) -> games iterating
        self._waiting: deque = deque()  # (key, game) waiting for a turn

    def __len__(self) -> int:
        return len(self._waiting) + sum(map(len, self._groups.values()))

    def add(self, problem: GameProblem, warm_start, options: SolverOptions, warm_duals,
            done: Callable[[GameSolution], None], error: Callable[[Exception], None] | None = None) -> None:
        """A game to iterate from the next round it has a turn in; ValueError for a warm start
        that does not fit."""
        entry = _Entry(_SQP(problem, options, warm_start, warm_duals), time.perf_counter(), done, error)
        # each game keeps its own time limit: games that differ only in theirs (a deadline's
        # budgets, computed game by game) iterate together
        key = (potential.stack_key(problem), replace(options, time_limit_s=_ANY_TIME))
        self._waiting.append((key, entry))

    def round(self) -> None:
        iterating, joining = sum(map(len, self._groups.values())), {}
        while self._waiting:
            budgeted = self._waiting[0][1].sqp.options.time_limit_s < _ANY_TIME
            cap = self.budgeted_limit if budgeted and self.budgeted_limit is not None else self.limit
            if cap is not None and iterating >= cap:
                break
            key, entry = self._waiting.popleft()
            joining.setdefault(key, []).append(entry)
            iterating += 1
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
        e.sqp.iterations += 1
        dr = e.sqp.direction()
        if dr is None:
            ended.append((e, SolveStatus.QP_FAILED))
        else:
            dirs.append((e, dr))
    # near the solution an exact step is judged by the KKT residual at its end point
    tried = [(e, dr) for e, dr in dirs if dr.exact and o.local_acceptance < 1.0]
    lins = _linearisations([e.sqp for e, _ in tried], [(e.sqp.z + dr.d, dr.y, dr.mu) for e, dr in tried])
    trials = {id(e): (lin, _kkt(lin, dr.y, dr.mu)) for (e, dr), lin in zip(tried, lins)}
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


def _linearisations(sqps: list["_SQP"], points) -> list[potential.Linearisation]:
    """The linearisations of games of one group at their points (z, y, mu), in one pass."""
    if not sqps:
        return []
    o = sqps[0].options
    Z, Y, MU = (np.stack(a) for a in zip(*points))
    return potential.linearise_many([s.problem for s in sqps], Z, Y, MU, o.hessian_floor, o.augmentation)


def _model(sqps: list["_SQP"]) -> None:
    """The model of each game at its iterate."""
    for s, lin in zip(sqps, _linearisations(sqps, [(s.z, s.y, s.mu) for s in sqps])):
        s.lin = lin
        s.kkt = _kkt(lin, s.y, s.mu)
        s.best_kkt = min(s.best_kkt, max(s.kkt))


def _start(problem: GameProblem, L: potential.Layout, warm_start, warm_duals) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first iterate (z, y, mu): a cold start, or the warm start with the new x0 and its
    controls clipped to the bounds; the warm duals where they fit this problem's shape."""
    if warm_start is None:
        X, U = initial_guess(problem)
    else:
        X, U = check_trajectories(problem.spec, *warm_start)
    b = problem.spec.bounds
    U = np.stack([np.clip(U[..., 0], -b.yaw_rate_max, b.yaw_rate_max),
                  np.clip(U[..., 1], b.accel_min, b.accel_max)], -1)
    if warm_start is not None:
        # the new x0 pasted onto the old states: re-rolling the controls from x0 instead
        # drifts over the horizon and doubles the iterations in the loop
        X = X.copy()
        X[:, 0] = problem.x0
    y, mu = np.zeros(L.neq), np.zeros(L.nin)
    if warm_duals is not None:
        wy, wmu = np.asarray(warm_duals[0], float), np.asarray(warm_duals[1], float).ravel()
        # duals of another problem shape (say, fewer keep-out regions) are of no use here
        if wy.shape == (L.M, L.N - 1, 4) and wmu.size == L.nin and np.all(np.isfinite(wy)) and np.all(np.isfinite(wmu)):
            y, mu = wy.transpose(1, 0, 2).ravel().copy(), np.maximum(wmu, 0.0)
    return L.pack(X, U), y, mu


@dataclass(frozen=True)
class _Direction:
    """A QP's step d and its multipliers; `exact` when it came from the exact model."""

    d: np.ndarray
    y: np.ndarray
    mu: np.ndarray
    exact: bool
    l1: float  # the l1 constraint violation at the iterate it starts from


class _SQP:
    """One solve's iterates. Each iteration: `direction` (the model, exact or convexified, and
    its QP), `accept` (the KKT test of a full exact step, else the merit line search),
    `advance` (the new iterate and the model for the next one)."""

    def __init__(self, problem: GameProblem, options: SolverOptions, warm_start, warm_duals):
        self.problem, self.options = problem, options
        self.L = potential.layout_of(problem)
        self.z, self.y, self.mu = _start(problem, self.L, warm_start, warm_duals)
        self.qp_exact, self.qp_convex, self.qp_elastic, self.kkt_active = _workspaces(self.L, options)
        self.nu = options.merit_penalty_init
        self.iterations = self.qp_iterations = self.active_set_steps = 0
        self.use_exact = warm_start is not None
        self.skip, self.backoff_len = 0, 1
        # the model at the iterate, set by `Lockstep`, which linearises its games together
        self.lin: potential.Linearisation | None = None
        self.kkt = (np.inf, np.inf, np.inf)
        self.best_kkt = np.inf

    def converged(self) -> bool:
        stat, linf, comp = self.kkt
        o = self.options
        return stat <= o.tol_stationarity and linf <= o.tol_feasibility and comp <= o.tol_complementarity

    def _set_qp_tolerance(self) -> None:
        o = self.options
        tol = o.qp_tolerance
        if o.qp_adaptive:
            # far from the solution a step needs no 1e-8 accuracy (an inexact SQP step): the
            # QPs are solved to qp_forcing times the KKT residual, rounded down to a power of
            # ten, between qp_tolerance and _QP_TOL_MAX
            r = o.qp_forcing * max(self.kkt)
            tol = min(_QP_TOL_MAX, max(tol, 10.0 ** np.floor(np.log10(max(r, 1e-300)))))
        for qp in (self.qp_exact, self.qp_convex, self.qp_elastic):
            qp.set_tolerance(tol)  # set every time: the workspaces are shared between solves

    def direction(self) -> _Direction | None:
        """The step of this iteration's QP: the exact model's if it is a descent direction of
        the merit, else the convexified model's, else the elastic one's; None if all fail."""
        lin, o, L = self.lin, self.options, self.L
        bvec = np.concatenate([-lin.c, lin.g])
        l1, _ = _violation(lin.c, lin.g)
        self._set_qp_tolerance()
        sol = self._exact_qp(bvec) if self.use_exact else None
        exact = sol is not None and sol.ok and float(lin.grad @ sol.x) - self.nu * l1 < 0.0
        if exact:
            d = sol.x
        else:
            # the augmented exact Hessian was not convex enough here: blockwise convexified
            sol = self.qp_convex.solve(lin.H_convex, lin.grad, lin.A_vals, bvec)
            self.qp_iterations += sol.iterations
            if not sol.ok:
                # linearised constraints inconsistent: least-violation step (elastic mode)
                weight = o.elastic_weight * max(1.0, float(np.max(np.abs(lin.grad))))
                sol = self.qp_elastic.solve_elastic(lin.H_convex, lin.grad, lin.A_vals, bvec, weight)
                self.qp_iterations += sol.iterations
                if not sol.ok:
                    return None
                self.nu = max(self.nu, weight)
            d = sol.x[: L.nz]
        duals = sol.z[: L.neq + L.nin]
        y_qp, mu_qp = duals[: L.neq], np.maximum(duals[L.neq:], 0.0)
        if exact:
            # with rho Jc^T Jc in the Hessian the QP's equality duals carry rho Jc^T Jc d =
            # -rho Jc^T c; the multipliers of the problem itself are y_qp - rho c
            y_qp = y_qp - o.augmentation * lin.c
        return _Direction(d, y_qp, mu_qp, exact, l1)

    def _exact_qp(self, bvec: np.ndarray) -> _QPResult:
        """The exact model's QP: on the predicted active set if that proves to be its
        solution, else by Clarabel."""
        lin, o = self.lin, self.options
        H = lin.H_damped(o.pair_curvature)
        sol = None
        if o.qp_active_set_tries:
            sol = self.kkt_active.solve(H, lin.grad, lin.A_vals, bvec, predicted_active(self.mu, lin.g),
                                        o.qp_active_set_tries)
        if sol is not None:
            self.active_set_steps += 1
            return _QPResult("Solved", sol.x, sol.z, 0)
        sol = self.qp_exact.solve(H, lin.grad, lin.A_vals, bvec)
        self.qp_iterations += sol.iterations
        return sol

    def accept(self, dr: _Direction, trial: tuple | None) -> tuple[float, tuple | None] | None:
        """(step length, the full step's linearisation and KKT residuals if it was made), or
        None when the line search fails. `trial`: the full step's (linearisation, KKT
        residuals) when the step is exact and local acceptance is on, else None."""
        o, lin = self.options, self.lin
        self.nu = max(self.nu, 1.1 * float(max(np.max(np.abs(dr.y), initial=0.0), np.max(dr.mu, initial=0.0))))
        merit0 = lin.value + self.nu * dr.l1
        slope = float(lin.grad @ dr.d) - self.nu * dr.l1
        if trial is not None:
            # near the solution the full exact step is a Newton step on the KKT conditions,
            # which the l1 merit can refuse for its second-order constraint violation (the
            # Maratos effect); it is taken when it cuts the KKT residual enough instead.
            # Judged against the best residual so far, not the current one: against the
            # current one this test and the merit's alternated in a two-iterate cycle
            if max(trial[1]) <= o.local_acceptance * self.best_kkt:
                return 1.0, trial
        alpha = 1.0
        while alpha >= o.min_step:
            # the full step's values are in the trial linearisation already
            ev = trial[0] if alpha == 1.0 and trial is not None else potential.evaluate(self.problem, self.z + alpha * dr.d)
            l1a, _ = _violation(ev.c, ev.g)
            # the last term admits steps whose change is lost in floating-point round-off
            if ev.value + self.nu * l1a <= merit0 + o.armijo * alpha * min(slope, 0.0) + 1e-12 * max(1.0, abs(merit0)):
                return alpha, trial
            alpha *= o.backtrack
        return None

    def advance(self, dr: _Direction, alpha: float, trial) -> bool:
        """Take the step; whether the new iterate still needs its model (else the trial's is it)."""
        o = self.options
        self.z = self.z + alpha * dr.d
        # Newton-like phase once the convexified model takes full steps near feasibility. An
        # exact step that failed or needed backtracking says the iterate is not yet in the
        # exact model's region: the next 1, 2, 4, ... iterations use the convexified model
        if self.use_exact:
            if dr.exact and alpha == 1.0:
                self.backoff_len = 1
            elif o.skip_failed_exact:
                self.skip, self.backoff_len = self.backoff_len, min(2 * self.backoff_len, _MAX_BACKOFF)
        self.use_exact = (alpha == 1.0 and dr.l1 <= o.exact_switch * max(1.0, abs(self.lin.value))
                          and self.skip == 0)
        self.skip = max(0, self.skip - 1)
        self.y = self.y + alpha * (dr.y - self.y)
        self.mu = self.mu + alpha * (dr.mu - self.mu)
        if alpha == 1.0 and trial is not None:
            self.lin, self.kkt = trial
            self.best_kkt = min(self.best_kkt, max(self.kkt))
            return False
        return True

    def solution(self, status: SolveStatus, solve_time_s: float) -> GameSolution:
        L, lin, problem = self.L, self.lin, self.problem
        X, U = L.unpack(self.z, problem.x0)
        # every exit from the loop leaves lin at the final z: its values are the solution's
        _, linf = _violation(lin.c, lin.g)
        pair_rows = lin.g[: L.rows.collision]
        if problem.relaxation is not None:
            pair_rows = pair_rows - problem.relaxation[0].ravel()  # the true clearance, not the relaxed row
        return GameSolution(
            status=status, X=X, U=U,
            dual_dynamics=self.y.reshape(L.N - 1, L.M, 4).transpose(1, 0, 2).copy(),
            dual_inequality=self.mu.copy(), iterations=self.iterations, qp_iterations=self.qp_iterations,
            solve_time_s=solve_time_s, stationarity=self.kkt[0], max_violation=linf,
            min_clearance_m=float(np.min(pair_rows, initial=np.inf)), potential=lin.value,
            active_set_steps=self.active_set_steps,
        )


def kkt_at(problem: GameProblem, X: np.ndarray, U: np.ndarray, dual_dynamics: np.ndarray,
           dual_inequality: np.ndarray, options: SolverOptions = SolverOptions()) -> tuple[float, float, float]:
    """(stationarity, feasibility, complementarity) of the potential problem at X (M, N, 4),
    U (M, N-1, 2) with multipliers (M, N-1, 4) and (n_in,): one linearisation, to check a
    solution that came from elsewhere. Raises ValueError if the shapes do not fit the problem."""
    L = potential.layout_of(problem)
    X, U = check_trajectories(problem.spec, X, U)
    y = np.asarray(dual_dynamics, float)
    mu = np.asarray(dual_inequality, float).ravel()
    if y.shape != (L.M, L.N - 1, 4) or mu.size != L.nin:
        raise ValueError(f"multipliers of shapes {y.shape} and ({mu.size},), expected {(L.M, L.N - 1, 4)} and ({L.nin},)")
    y = y.transpose(1, 0, 2).ravel()
    lin = potential.linearise(problem, L.pack(X, U), y, mu, options.hessian_floor, options.augmentation)
    return _kkt(lin, y, mu)
