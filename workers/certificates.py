"""Certificates that a solution is a Nash equilibrium of the original game, computed without
the potential reformulation: each player's own cost J^v is coded here from the paper's
definition, its KKT residual uses that cost's gradient (central finite differences) and its
own multipliers fitted by bounded least squares, and its best-response gap re-optimises the
player alone (others fixed) by single shooting with SciPy's SLSQP.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy import optimize

from . import dynamics, potential
from .layout import Layout, layout_of
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.solution import GameSolution

NEAR_ACTIVE = 1e-3  # constraints below this value [m] may carry a multiplier; each pays complementarity
FD_STEP = 1e-6


def player_cost(problem: GameProblem, X: np.ndarray, U: np.ndarray, v: int) -> float:
    """J^v = sum_k 1/2 (x_k - xf)^T Q (x_k - xf) + 1/2 u_k^T R u_k (terminal Q_f at the last
    knot) + gamma^v sum_{mu != v} sum_k max(0, eta (r^v + r^mu) - ||p^v_k - p^mu_k||_S)^2, the
    norm's lateral part scaled by the weights' lateral_scale.
    X (M, N, 4), U (M, N-1, 2); knots 1..N-1 (x_0 is given)."""
    spec, th = problem.spec, problem.theta
    w = spec.weights
    e = X[v, 1:] - np.array([0.0, th[v, 1], 0.0, th[v, 0]])
    lane = spec.lane_factors[v]
    q = np.array([0.0, lane * w.q[0], *w.q[1:]])
    qf = np.array([0.0, lane * w.q_terminal[0], *w.q_terminal[1:]])
    cost = 0.5 * np.sum(q * e[:-1] ** 2) + 0.5 * np.sum(qf * e[-1] ** 2)
    cost += 0.5 * np.sum(np.array(w.r) * U[v] ** 2)
    for mu in range(spec.n_players):
        if mu == v:
            continue
        delta = X[v, 1:, :2] - X[mu, 1:, :2]
        dist = np.sqrt(delta[:, 0] ** 2 + (w.lateral_scale * delta[:, 1]) ** 2)
        act = w.eta * (spec.radii[v] + spec.radii[mu])
        cost += th[v, 2] * np.sum(np.maximum(0.0, act - dist) ** 2)
    return float(cost)


def _player_columns(L: Layout, v: int) -> np.ndarray:
    return np.concatenate([L.iu[v].ravel(), L.ix[v].ravel()])


def kkt_residual(problem: GameProblem, sol: GameSolution, v: int) -> float:
    """Player v's KKT residual (stationarity and complementarity) with its own best
    multipliers, relative to max(1, ||grad J^v||_inf)."""
    L = layout_of(problem)
    z = L.pack(sol.X, sol.U)
    cols = _player_columns(L, v)
    grad = np.empty(cols.size)
    for i, c in enumerate(cols):
        zp, zm = z.copy(), z.copy()
        zp[c] += FD_STEP
        zm[c] -= FD_STEP
        grad[i] = (player_cost(problem, *L.unpack(zp, problem.x0), v)
                   - player_cost(problem, *L.unpack(zm, problem.x0), v)) / (2 * FD_STEP)
    lin = potential.linearise(problem, z, np.zeros(L.neq), np.zeros(L.nin), 1e-4, 0.0)
    A = L.A.matrix(lin.A_vals).tocsr()[:, cols]  # rows [Jc ; -G] restricted to v's columns
    touches = np.asarray(abs(A).sum(axis=1)).ravel() > 0
    eq = np.flatnonzero(touches[: L.neq])
    ineq = np.flatnonzero(touches[L.neq :] & (lin.g <= NEAR_ACTIVE))
    rows = np.concatenate([eq, L.neq + ineq])
    # grad + At @ [lam; nu] = 0 and nu_i g_i = 0 with nu >= 0, in the least-squares sense: a
    # constraint an interior-point solver leaves 1e-5 m off its bound still carries its
    # multiplier, and pays for it in the complementarity rows
    At = A[rows].toarray().T
    comp = np.zeros((ineq.size, rows.size))
    comp[np.arange(ineq.size), eq.size + np.arange(ineq.size)] = lin.g[ineq]
    lb = np.concatenate([np.full(eq.size, -np.inf), np.zeros(ineq.size)])
    res = optimize.lsq_linear(np.vstack([At, comp]), np.concatenate([-grad, np.zeros(ineq.size)]),
                              bounds=(lb, np.full(rows.size, np.inf)), tol=1e-14, method="bvls")
    r = np.concatenate([grad + At @ res.x, comp @ res.x])
    return float(np.max(np.abs(r)) / max(1.0, np.max(np.abs(grad))))


def best_response_gap(problem: GameProblem, sol: GameSolution, v: int) -> float:
    """(J^v(solution) - J^v(best response)) / max(1, |J^v(solution)|), others fixed."""
    spec = problem.spec
    b = spec.bounds
    X0, U0 = sol.X, sol.U
    K = spec.n_knots - 1
    r, rr = np.asarray(spec.radii), spec.road_radii()
    # the problem the solver solved: rows that x0 violates start relaxed
    M = spec.n_players
    iu = np.triu_indices(M, 1)
    pair = np.zeros((M, M), int)
    pair[iu] = pair[iu[::-1]] = np.arange(iu[0].size)
    allow_pair, allow_up, allow_low = problem.relaxation or (np.zeros((iu[0].size, K)), np.zeros((M, K)), np.zeros((M, K)))

    def roll(uflat):
        U = U0.copy()
        U[v] = uflat.reshape(K, 2)
        X = X0.copy()
        X[v] = dynamics.rollout(problem.x0[v : v + 1], U[v : v + 1], spec.dt)[0]
        return X, U

    def cons(uflat):
        X, _ = roll(uflat)
        p = X[v, 1:, :2]
        out = []
        for mu in range(spec.n_players):
            if mu != v:
                out.append(np.linalg.norm(p - X[mu, 1:, :2], axis=-1) - (r[v] + r[mu]) + allow_pair[pair[v, mu]])
        low, _ = spec.road.lower(p[:, 0])
        out += [spec.road.y_max - rr[v] - p[:, 1] + allow_up[v], p[:, 1] - rr[v] - low + allow_low[v],
                X[v, 1:, 3], b.speed_max - X[v, 1:, 3]]
        ko = problem.keep_out
        if ko is not None and ko.player == v:
            dlt = p[None] - ko.centers
            out.append(np.sqrt(np.einsum("kti,ktij,ktj->kt", dlt, ko.shapes, dlt)).ravel() - 1.0)
        return np.concatenate(out)

    def cost(uflat):
        return player_cost(problem, *roll(uflat), v)

    u0 = U0[v].ravel()
    bounds = [(-b.yaw_rate_max, b.yaw_rate_max), (b.accel_min, b.accel_max)] * K
    j0 = cost(u0)
    res = optimize.minimize(cost, u0, method="SLSQP", bounds=bounds,
                            constraints=[{"type": "ineq", "fun": cons}],
                            options={"maxiter": 200, "ftol": 1e-12})
    j1 = cost(res.x)
    if np.min(cons(res.x)) < -1e-6:  # an infeasible "improvement" does not count
        j1 = j0
    return float(max(0.0, j0 - j1) / max(1.0, abs(j0)))


def certify(problem: GameProblem, sol: GameSolution) -> GameSolution:
    """The solution with kkt_residual (M,) and best_response_gap (M,) filled in."""
    M = problem.spec.n_players
    kkt = np.array([kkt_residual(problem, sol, v) for v in range(M)])
    gap = np.array([best_response_gap(problem, sol, v) for v in range(M)])
    return replace(sol, kkt_residual=kkt, best_response_gap=gap)
