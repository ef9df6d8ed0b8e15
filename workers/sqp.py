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

from dataclasses import dataclass

import numpy as np

from . import dynamics, potential
from .active_set import predicted_active
from .layout import Layout, layout_of
from .qp import QPResult, workspaces
from lucidgames.protocol.game import GameProblem, check_trajectories
from lucidgames.protocol.solution import GameSolution, SolverOptions, SolveStatus

_MAX_BACKOFF = 8  # iterations without the exact model after repeated failures of it
_QP_TOL_MAX = 1e-4  # loosest QP tolerance of an adaptive solve


def violation(ev_c: np.ndarray, ev_g: np.ndarray) -> tuple[float, float]:
    """(l1 norm, inf norm) of the constraint violation."""
    neg = np.maximum(0.0, -ev_g)
    l1 = float(np.sum(np.abs(ev_c)) + np.sum(neg))
    linf = float(max(np.max(np.abs(ev_c), initial=0.0), np.max(neg, initial=0.0)))
    return l1, linf


def kkt_residuals(lin: potential.Linearisation, y: np.ndarray, mu: np.ndarray) -> tuple[float, float, float]:
    """(stationarity, feasibility, complementarity) of the potential problem at a
    linearisation point with multipliers y, mu; stationarity relative to the cost
    gradient's scale, since QP round-off limits the absolute residual."""
    r = lin.grad + lin.transpose_times(np.concatenate([y, mu]))  # Jc^T y - G^T mu
    stat = float(np.max(np.abs(r))) / max(1.0, float(np.max(np.abs(lin.grad))))
    _, linf = violation(lin.c, lin.g)
    comp = float(np.max(np.abs(mu * np.maximum(lin.g, 0.0)), initial=0.0))
    return stat, linf, comp


def initial_guess(problem: GameProblem) -> tuple[np.ndarray, np.ndarray]:
    """Cold start: zero controls rolled out from x0 (constant speed, straight)."""
    M, N = problem.spec.n_players, problem.spec.n_knots
    U = np.zeros((M, N - 1, 2))
    return dynamics.rollout(problem.x0, U, problem.spec.dt), U


def _start(problem: GameProblem, L: Layout, warm_start, warm_duals) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


class SQP:
    """One solve's iterates. Each iteration: `direction` (the model, exact or convexified, and
    its QP), `accept` (the KKT test of a full exact step, else the merit line search),
    `advance` (the new iterate and the model for the next one)."""

    def __init__(self, problem: GameProblem, options: SolverOptions, warm_start, warm_duals):
        self.problem, self.options = problem, options
        self.L = layout_of(problem)
        self.stack = potential.Stack([problem])  # its layout and weights, built once a solve
        self.z, self.y, self.mu = _start(problem, self.L, warm_start, warm_duals)
        self.qp_exact, self.qp_convex, self.qp_elastic, self.kkt_active = workspaces(self.L, options)
        self.nu = options.merit_penalty_init
        self.iterations = self.qp_iterations = self.active_set_steps = 0
        self.use_exact = warm_start is not None
        self.skip, self.backoff_len = 0, 1
        # the model at the iterate, set by `Lockstep`, which linearises its games together
        self.lin: potential.Linearisation | None = None
        self.kkt = (np.inf, np.inf, np.inf)
        self.best_kkt = np.inf

    def set_model(self, lin: potential.Linearisation) -> None:
        """The model at the current iterate (`Lockstep` linearises its games together)."""
        self.lin = lin
        self.kkt = kkt_residuals(lin, self.y, self.mu)
        self.best_kkt = min(self.best_kkt, max(self.kkt))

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
        self.iterations += 1
        lin, o, L = self.lin, self.options, self.L
        bvec = np.concatenate([-lin.c, lin.g])
        l1, _ = violation(lin.c, lin.g)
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

    def _exact_qp(self, bvec: np.ndarray) -> QPResult:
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
            return QPResult("Solved", sol.x, sol.z, 0)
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
            ev = (trial[0] if alpha == 1.0 and trial is not None
                  else potential.evaluate(self.problem, self.z + alpha * dr.d, self.stack))
            l1a, _ = violation(ev.c, ev.g)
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
        _, linf = violation(lin.c, lin.g)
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
    L = layout_of(problem)
    X, U = check_trajectories(problem.spec, X, U)
    y = np.asarray(dual_dynamics, float)
    mu = np.asarray(dual_inequality, float).ravel()
    if y.shape != (L.M, L.N - 1, 4) or mu.size != L.nin:
        raise ValueError(f"multipliers of shapes {y.shape} and ({mu.size},), expected {(L.M, L.N - 1, 4)} and ({L.nin},)")
    y = y.transpose(1, 0, 2).ravel()
    lin = potential.linearise(problem, L.pack(X, U), y, mu, options.hessian_floor, options.augmentation)
    return kkt_residuals(lin, y, mu)
