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
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse

from . import dynamics, potential
from .active_set import ActiveSetKKT, predicted_active
from lucidgames.protocol.game import GameProblem, check_trajectories
from lucidgames.protocol.solution import GameSolution, SolverOptions, SolveStatus

_QP_OK = {"Solved", "AlmostSolved"}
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
            # a Clarabel solver that failed once was measured failing every later QP it
            # was updated with (NumericalError after one iteration): set up anew instead
            self.solver = None
        return _QPResult(str(sol.status), np.asarray(sol.x), r * np.asarray(sol.z), sol.iterations)

    def solve(self, H_data, q, A_vals, b) -> "_QPResult":
        L = self.L
        # each inequality row g + G d >= 0 divided by max(1, g): an equivalent QP in which
        # far-inactive rows (a car 30 m away) no longer set the interior point's scale; a
        # third fewer interior-point iterations measured. It depends on this QP's data only,
        # and the multipliers are scaled back.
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
    t0 = time.perf_counter()
    L = potential.layout_of(problem)
    if warm_start is None:
        X, U = initial_guess(problem)
    else:
        X, U = check_trajectories(problem.spec, *warm_start)
    b = problem.spec.bounds
    U = np.stack([np.clip(U[..., 0], -b.yaw_rate_max, b.yaw_rate_max),
                  np.clip(U[..., 1], b.accel_min, b.accel_max)], -1)
    if warm_start is not None:
        # the new x0 pasted onto the old states (re-rolling the controls from x0 instead
        # drifts over the horizon and measured twice the iterations in the loop)
        X = X.copy()
        X[:, 0] = problem.x0
    z = L.pack(X, U)
    y = np.zeros(L.neq)
    mu = np.zeros(L.nin)
    if warm_duals is not None:
        wy, wmu = np.asarray(warm_duals[0], float), np.asarray(warm_duals[1], float).ravel()
        # duals of another problem shape (say, fewer keep-out regions) are of no use here
        if wy.shape == (L.M, L.N - 1, 4) and wmu.size == L.nin and np.all(np.isfinite(wy)) and np.all(np.isfinite(wmu)):
            y, mu = wy.transpose(1, 0, 2).ravel().copy(), np.maximum(wmu, 0.0)
    qp_exact, qp_convex, qp_elastic, kkt_active = _workspaces(L, options)
    nu = options.merit_penalty_init
    status = SolveStatus.MAX_ITERATIONS
    qp_iters = 0
    active_solves = 0
    it = 0
    use_exact = warm_start is not None
    skip, backoff_len = 0, 1
    lin = potential.linearise(problem, z, y, mu, options.hessian_floor, options.augmentation)
    stat, linf, comp = _kkt(lin, y, mu)
    best_kkt = max(stat, linf, comp)
    while True:
        if stat <= options.tol_stationarity and linf <= options.tol_feasibility and comp <= options.tol_complementarity:
            status = SolveStatus.SOLVED
            break
        if it >= options.max_iterations:
            break
        it += 1
        bvec = np.concatenate([-lin.c, lin.g])
        l1, _ = _violation(lin.c, lin.g)
        tol = options.qp_tolerance
        if options.qp_adaptive:
            # far from the solution a step needs no 1e-8 accuracy (an inexact SQP step):
            # the QPs are solved to qp_forcing times the KKT residual, rounded down to a
            # power of ten, between qp_tolerance and _QP_TOL_MAX (8-10 % less time measured,
            # SQP iterations unchanged)
            r = options.qp_forcing * max(stat, linf, comp)
            tol = min(_QP_TOL_MAX, max(tol, 10.0 ** np.floor(np.log10(max(r, 1e-300)))))
        for qp in (qp_exact, qp_convex, qp_elastic):
            qp.set_tolerance(tol)  # set every time: the workspaces are shared between solves
        ok = False
        if use_exact:
            H = lin.H_damped(options.pair_curvature)
            sol = None
            if options.qp_active_set_tries:
                sol = kkt_active.solve(H, lin.grad, lin.A_vals, bvec, predicted_active(mu, lin.g),
                                       options.qp_active_set_tries)
            if sol is not None:
                active_solves += 1
                sol = _QPResult("Solved", sol.x, sol.z, 0)
            else:
                sol = qp_exact.solve(H, lin.grad, lin.A_vals, bvec)
            qp_iters += sol.iterations
            ok = sol.ok
            d = sol.x
            ok = ok and float(lin.grad @ d) - nu * l1 < 0.0
        if not ok:
            # the augmented exact Hessian was not convex enough here: blockwise convexified
            sol = qp_convex.solve(lin.H_convex, lin.grad, lin.A_vals, bvec)
            qp_iters += sol.iterations
            if not sol.ok:
                # linearised constraints inconsistent: least-violation step (elastic mode)
                weight = options.elastic_weight * max(1.0, float(np.max(np.abs(lin.grad))))
                sol = qp_elastic.solve_elastic(lin.H_convex, lin.grad, lin.A_vals, bvec, weight)
                qp_iters += sol.iterations
                if not sol.ok:
                    status = SolveStatus.QP_FAILED
                    break
                nu = max(nu, weight)
            d = sol.x[: L.nz]
        duals = sol.z[: L.neq + L.nin]
        y_qp, mu_qp = duals[: L.neq], np.maximum(duals[L.neq :], 0.0)
        if ok:
            # with rho Jc^T Jc in the Hessian the QP's equality duals carry rho Jc^T Jc d =
            # -rho Jc^T c; the multipliers of the problem itself are y_qp - rho c
            y_qp = y_qp - options.augmentation * lin.c
        nu = max(nu, 1.1 * float(max(np.max(np.abs(y_qp), initial=0.0), np.max(mu_qp, initial=0.0))))
        merit0 = lin.value + nu * l1
        slope = float(lin.grad @ d) - nu * l1
        alpha = 1.0
        accepted = False
        trial = None
        if ok and options.local_acceptance < 1.0:
            # near the solution the full exact step is a Newton step on the KKT conditions,
            # which the l1 merit can refuse for its second-order constraint violation (the
            # Maratos effect); it is taken when it cuts the KKT residual enough instead
            trial = potential.linearise(problem, z + d, y_qp, mu_qp, options.hessian_floor, options.augmentation)
            kkt_t = _kkt(trial, y_qp, mu_qp)
            # against the best residual so far, not the current one: steps this test takes
            # may raise the merit and steps the merit takes may raise the residual, and
            # the two alternated forever on some far warm starts (a two-iterate cycle);
            # measured against a record it can only lower, the test holds finitely often
            # unless the residual goes to zero
            accepted = max(kkt_t) <= options.local_acceptance * best_kkt
        while not accepted and alpha >= options.min_step:
            # the full step's values are in the trial linearisation already
            ev = trial if alpha == 1.0 and trial is not None else potential.evaluate(problem, z + alpha * d)
            l1a, _ = _violation(ev.c, ev.g)
            # the last term admits steps whose change is lost in floating-point round-off
            if ev.value + nu * l1a <= merit0 + options.armijo * alpha * min(slope, 0.0) + 1e-12 * max(1.0, abs(merit0)):
                accepted = True
                break
            alpha *= options.backtrack
        if not accepted:
            status = SolveStatus.LINE_SEARCH_FAILED
            break
        z = z + alpha * d
        # Newton-like phase once the convexified model takes full steps near feasibility.
        # An exact step that failed or needed backtracking says the iterate is not yet in
        # the exact model's region: the next 1, 2, 4, ... iterations (doubling with each
        # such step in a row) use the convexified model, so QPs are not spent on it in turn.
        if use_exact:
            if ok and alpha == 1.0:
                backoff_len = 1
            elif options.skip_failed_exact:
                skip, backoff_len = backoff_len, min(2 * backoff_len, _MAX_BACKOFF)
        use_exact = alpha == 1.0 and l1 <= options.exact_switch * max(1.0, abs(lin.value)) and skip == 0
        skip = max(0, skip - 1)
        y = y + alpha * (y_qp - y)
        mu = mu + alpha * (mu_qp - mu)
        if alpha == 1.0 and trial is not None:
            lin, (stat, linf, comp) = trial, kkt_t
        else:
            lin = potential.linearise(problem, z, y, mu, options.hessian_floor, options.augmentation)
            stat, linf, comp = _kkt(lin, y, mu)
        best_kkt = min(best_kkt, max(stat, linf, comp))
    X, U = L.unpack(z, problem.x0)
    # every exit from the loop leaves lin at the final z: its values are the solution's
    _, linf = _violation(lin.c, lin.g)
    pair_rows = lin.g[: L.rows.collision]
    if problem.relaxation is not None:
        pair_rows = pair_rows - problem.relaxation[0].ravel()  # the true clearance, not the relaxed row
    clearance = float(np.min(pair_rows, initial=np.inf))
    solution = GameSolution(
        status=status, X=X, U=U,
        dual_dynamics=y.reshape(L.N - 1, L.M, 4).transpose(1, 0, 2).copy(),
        dual_inequality=mu.copy(), iterations=it, qp_iterations=qp_iters,
        solve_time_s=time.perf_counter() - t0, stationarity=stat, max_violation=linf,
        min_clearance_m=clearance, potential=lin.value, active_set_steps=active_solves,
    )
    if options.certify:
        from .certificates import certify

        solution = certify(problem, solution)
    return solution


