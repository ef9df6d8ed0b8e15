"""The weighted-potential problem of the game, evaluated and linearised in vectorised form.

P(z) = sum_v T^v / gamma^v + sum_{v<mu} sum_k max(0, eta (r^v + r^mu) - ||p^v_k - p^mu_k||)^2
subject to the dynamics c(z) = 0 and the inequalities g(z) >= 0 (pairwise collision disks,
road edges, keep-out regions, control and speed bounds). A local minimiser of P is a local
generalized Nash equilibrium of the game (see the README's solver section).

The decision vector's layout and the derivatives' sparsity are `workers.layout`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import dynamics
from .layout import Layout, layout_of
from lucidgames.protocol.game import GameProblem


@dataclass(frozen=True)
class Evaluation:
    """Potential value, equality residuals c (neq,) and inequality values g (nin,)."""

    value: float
    c: np.ndarray
    g: np.ndarray


@dataclass(frozen=True)
class HessianParts:
    """Pieces of the Hessian of the Lagrangian P + y.c - mu.g, in Layout.HJ's block order:
    the diagonal (nz,) of the Gauss-Newton model and of the exact one, the dynamics blocks over
    (psi, v, om, a) of knots 1.. (M, T-1, 4, 4) and of knot 0 (M, 2, 2), the pairs' penalty and
    collision Hessians over (p_i, p_j) (P, T, 4, 4) in both models, rho Jc^T Jc (neq, 6, 6) and
    the keep-out rows' (T, 2, 2) or (0,). `linearise_many` builds them with the games on a
    leading axis; `game(i)` is one game's."""

    diag: np.ndarray
    diag_exact: np.ndarray
    blk: np.ndarray
    b0: np.ndarray
    pen_gn: np.ndarray
    pen_exact: np.ndarray
    jtj: np.ndarray
    ko: np.ndarray

    def game(self, i: int) -> "HessianParts":
        return HessianParts(self.diag[i], self.diag_exact[i], self.blk[i], self.b0[i], self.pen_gn[i],
                            self.pen_exact[i], self.jtj[i], self.ko[i])


class Linearisation:
    """Values and derivatives at one point. A_vals are the entries of [Jc ; -G] in Layout.A
    order; the Hessian models (CSC data, upper triangle) are built on demand."""

    def __init__(self, L: Layout, value, grad, c, g, A_vals, parts: HessianParts, hessian_floor: float):
        self.L, self.value, self.grad, self.c, self.g, self.A_vals = L, value, grad, c, g, A_vals
        self._p, self._floor = parts, hessian_floor

    def transpose_times(self, w: np.ndarray) -> np.ndarray:
        """[Jc ; -G]^T w without building the matrix."""
        return np.bincount(self.L.A_cols, self.A_vals * w[self.L.A_rows], minlength=self.L.nz)

    @cached_property
    def H_exact(self) -> np.ndarray:
        """Layout.HJ data: tracking, dynamics curvature (-y . d2f), exact penalty and collision
        curvature, plus rho Jc^T Jc, which leaves the QP's solution unchanged (Jc d = -c is
        fixed) but convexifies the reduced problem."""
        return self.H_damped(1.0)

    def H_damped(self, keep: float) -> np.ndarray:
        """Layout.HJ data: H_exact with the curvature of the constraint rows and the pair
        penalty beyond Gauss-Newton (the pairs' tangential curvature and the keep-out
        rows', both concave, and the road edge's) times keep in [0, 1]; the dynamics and
        costs stay exact."""
        p = self._p
        # (1 - k) a + k b: exactly a at k = 0 and exactly b at k = 1
        diag = (1.0 - keep) * p.diag + keep * p.diag_exact
        pen = (1.0 - keep) * p.pen_gn + keep * p.pen_exact
        return self.L.HJ.data(np.concatenate([diag, p.blk.ravel(), p.b0.ravel(), pen.ravel(), p.jtj.ravel(),
                                              keep * p.ko.ravel()]))

    @cached_property
    def H_convex(self) -> np.ndarray:
        """Layout.H data: every block made positive semidefinite on its own."""
        p = self._p
        return self.L.H.data(np.concatenate([p.diag, _psd_clip(p.blk, self._floor).ravel(),
                                             _psd_clip(p.b0, self._floor).ravel(), p.pen_gn.ravel()]))


class Stack:
    """G problems of one shape solved together: their common spec and layout, and their
    per-game data stacked on a leading axis: x0 (G, M, 4), theta (G, M, 3), relaxation
    (three arrays (G, ., N-1) or None), keep-out centres (G, K, N-1, 2) and shapes
    (G, K, N-1, 2, 2) or None."""

    def __init__(self, problems: Sequence[GameProblem]):
        p0 = problems[0]
        self.spec, self.L, self.G = p0.spec, layout_of(p0), len(problems)
        self.x0 = np.asarray(p0.x0)[None] if self.G == 1 else np.stack([p.x0 for p in problems])
        self.theta = np.asarray(p0.theta)[None] if self.G == 1 else np.stack([p.theta for p in problems])
        relax = [p.relaxation for p in problems]
        self.relaxation = None if relax[0] is None else [np.stack(parts) for parts in zip(*relax)]
        ko = p0.keep_out
        self.ko_player = None if ko is None else ko.player
        self.ko_centers = None if ko is None else np.stack([p.keep_out.centers for p in problems])
        self.ko_shapes = None if ko is None else np.stack([p.keep_out.shapes for p in problems])
        # the cost's weights (Q, R, ref) and the pair rows' flat places in (G, nz): a solve's
        # every linearisation and evaluation reuses them
        self.weights = _weights(self)
        L, nz = self.L, self.L.nz
        offsets = (np.arange(self.G) * nz)[:, None]
        self.flat_pi = (offsets + L.ix[L.pi, :, 0:2].reshape(1, -1)).ravel()
        self.flat_pj = (offsets + L.ix[L.pj, :, 0:2].reshape(1, -1)).ravel()
        # constant Jacobian entries, read only (every use copies them into a new array)
        MT = L.M * (L.N - 1)
        self.ones_eq, self.ones_mt = np.ones((self.G, L.neq)), np.ones((self.G, MT))
        self.bound_sign = np.repeat(L.bound_sign[None], self.G, 0)

    def unpack(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Z (G, nz) -> X (G, M, N, 4), U (G, M, N-1, 2)."""
        L = self.L
        X = np.empty((self.G, L.M, L.N, 4))
        X[:, :, 0] = self.x0
        X[:, :, 1:] = Z[:, L.ix]
        return X, Z[:, L.iu]


def stack_key(problem: GameProblem) -> tuple:
    """Problems with equal keys can be evaluated and linearised together (`linearise_many`)."""
    ko = problem.keep_out
    return (problem.spec, layout_of(problem), problem.relaxation is None, None if ko is None else ko.player)


def _weights(S: Stack):
    L, w = S.L, S.spec.weights
    inv_g = 1.0 / S.theta[:, :, 2]  # (G, M)
    Q = np.zeros((S.G, L.M, L.N - 1, 4))
    Q[..., 1:] = np.array(w.q)
    Q[:, :, -1, 1:] = np.array(w.q_terminal)
    if S.spec.lane_weights:
        Q[..., 1] *= S.spec.lane_factors[:, None]
    Q *= inv_g[..., None, None]
    R = np.array(w.r)[None, None, None, :] * inv_g[..., None, None]  # (G, M, 1, 2)
    ref = np.zeros((S.G, L.M, 4))
    ref[..., 1] = S.theta[..., 1]
    ref[..., 3] = S.theta[..., 0]
    return Q, R, ref


def _pair_geometry(X: np.ndarray, S: Stack):
    L = S.L
    p = X[:, :, 1:, :2]
    delta = p[:, L.pi] - p[:, L.pj]  # (G, P, T, 2)
    d = np.sqrt(np.sum(delta**2, -1))
    n = delta / np.maximum(d, 1e-9)[..., None]
    r = np.asarray(S.spec.radii)
    rsum = (r[L.pi] + r[L.pj])[:, None]
    return d, n, rsum


def _inequalities(X: np.ndarray, U: np.ndarray, S: Stack, d, rsum, curvature=False):
    spec, G = S.spec, S.G
    r = spec.road_radii()[:, None]
    px, py, v = X[:, :, 1:, 0], X[:, :, 1:, 1], X[:, :, 1:, 3]
    low, dlow, d2low = spec.road.lower(px, curvature) if curvature else (*spec.road.lower(px), None)
    parts = [d - rsum, spec.road.y_max - r - py, py - r - low]
    if S.relaxation is not None:
        parts = [g + allow for g, allow in zip(parts, S.relaxation)]
    parts = [g.reshape(G, -1) for g in parts]
    ko_geom = None
    if S.ko_centers is not None:
        delta = X[:, S.ko_player, 1:, :2][:, None] - S.ko_centers  # (G, K, T, 2)
        Ed = np.einsum("gktij,gktj->gkti", S.ko_shapes, delta)
        sq = np.sqrt(np.maximum(np.sum(delta * Ed, -1), 1e-12))
        parts.append((sq - 1.0).reshape(G, -1))
        ko_geom = (Ed, sq)
    b = spec.bounds
    om, a = U[..., 0].reshape(G, -1), U[..., 1].reshape(G, -1)
    vv = v.reshape(G, -1)
    parts += [b.yaw_rate_max - om, om + b.yaw_rate_max, b.accel_max - a, a - b.accel_min, vv, b.speed_max - vv]
    return np.concatenate(parts, 1), dlow, d2low, ko_geom


def evaluate(problem: GameProblem, z: np.ndarray, stack: Stack | None = None) -> Evaluation:
    """`evaluate_many` of one problem; `stack`: its Stack, if one was built already."""
    return evaluate_many([problem], z[None], stack)[0]


def evaluate_many(problems: Sequence[GameProblem], Z: np.ndarray, stack: Stack | None = None) -> list[Evaluation]:
    """Potential value, c and g of problems of one `stack_key` at Z (G, nz) (`stack`: theirs,
    if built already)."""
    S = Stack(problems) if stack is None else stack
    X, U = S.unpack(Z)
    val, _, pairs = _value(S, X, U)
    d, rsum = pairs.d, pairs.rsum
    c = (X[:, :, 1:] - dynamics.step(X[:, :, :-1], U, S.spec.dt)).transpose(0, 2, 1, 3).reshape(S.G, -1)
    g, _, _, _ = _inequalities(X, U, S, d, rsum)
    return [Evaluation(float(val[i]), c[i], g[i]) for i in range(S.G)]


def _psd_clip(B: np.ndarray, floor: float) -> np.ndarray:
    w, V = np.linalg.eigh(B)
    return np.einsum("...ij,...j,...kj->...ik", V, np.maximum(w, floor), V)


@dataclass(frozen=True)
class _Pairs:
    """Pair geometry at knots 1..N-1: distances d (G, P, T) [m], unit normals n (G, P, T, 2),
    radius sums rsum (P, 1) [m], and the proximity penalty's gap max(0, eta rsum - ds)
    (G, P, T) [m], with its distance ds (G, P, T) [m] and that distance's gradient gs
    (G, P, T, 2) in p_i (d and n themselves without a lateral scale)."""

    d: np.ndarray
    n: np.ndarray
    rsum: np.ndarray
    gap: np.ndarray
    ds: np.ndarray
    gs: np.ndarray
    lateral_scale: float = 1.0


@dataclass(frozen=True)
class _Constraints:
    """Values and Jacobian entries of the dynamics rows c (G, neq) and the inequality rows g
    (G, nin), with what the Hessian needs of them: the dynamics' curvature weighted by the
    multipliers, the road edge's slope and curvature, and the keep-out rows' geometry."""

    c: np.ndarray
    g: np.ndarray
    eq_vals: np.ndarray
    A_vals: np.ndarray
    curv: np.ndarray  # (G, M, T, 4, 4) over (psi, v, om, a)
    d2low: np.ndarray | None
    ko_geom: tuple | None


def linearise(problem: GameProblem, z: np.ndarray, y: np.ndarray, mu: np.ndarray,
              hessian_floor: float, rho: float, stack: Stack | None = None) -> Linearisation:
    """Everything one SQP iteration needs at z, with multipliers y (neq,) and mu (nin,)."""
    return linearise_many([problem], z[None], y[None], mu[None], hessian_floor, rho, stack)[0]


def linearise_many(problems: Sequence[GameProblem], Z: np.ndarray, Y: np.ndarray, MU: np.ndarray,
                   hessian_floor: float, rho: float, stack: Stack | None = None) -> list[Linearisation]:
    """`linearise` of G problems of one `stack_key` at once, Z (G, nz), Y (G, neq), MU
    (G, nin): one pass of numpy calls over the stacked arrays instead of one per game, whose
    overhead is most of a small game's linearisation. Each game's values are those it gets
    alone. `stack`: the problems' Stack, if one was built already."""
    S = Stack(problems) if stack is None else stack
    X, U = S.unpack(Z)
    Q, R, ref = S.weights
    val, grad, pairs = _cost(S, X, U, Q, R, ref)
    cons = _constraints(S, X, U, Y, pairs)
    parts = _hessian_parts(S, Q, R, MU, pairs, cons, rho)
    return [Linearisation(S.L, float(val[i]), grad[i], cons.c[i], cons.g[i], cons.A_vals[i], parts.game(i),
                          hessian_floor) for i in range(S.G)]


def _value(S: Stack, X, U) -> tuple[np.ndarray, np.ndarray, _Pairs]:
    """The potential's values (G,): tracking, control effort and proximity penalty; with the
    tracking errors (G, M, N-1, 4) and the pairs' geometry its gradient needs."""
    Q, R, ref = S.weights
    e = X[:, :, 1:] - ref[:, :, None, :]
    val = 0.5 * np.sum(Q * e * e, axis=(1, 2, 3)) + 0.5 * np.sum(R * U * U, axis=(1, 2, 3))
    d, n, rsum = _pair_geometry(X, S)
    kappa = S.spec.weights.lateral_scale
    ds, gs = _penalty_distance(X, S.L, kappa, d, n)
    gap = np.maximum(0.0, S.spec.weights.eta * rsum - ds)  # (G, P, T)
    return val + np.sum(gap**2, axis=(1, 2)), e, _Pairs(d, n, rsum, gap, ds, gs, kappa)


def _cost(S: Stack, X, U, Q, R, ref) -> tuple[np.ndarray, np.ndarray, _Pairs]:
    """The potential's values (G,) and gradients (G, nz)."""
    L = S.L
    val, e, pairs = _value(S, X, U)
    grad = np.zeros((S.G, L.nz))
    grad[:, L.ix] = Q * e
    grad[:, L.iu] = R * U
    gp = -2.0 * pairs.gap[..., None] * pairs.gs  # d pen / d p_i
    flat = grad.reshape(-1)  # a view: add.at on flat indices takes numpy's fast path
    np.add.at(flat, S.flat_pi, gp.reshape(-1))
    np.add.at(flat, S.flat_pj, -gp.reshape(-1))
    return val, grad, pairs


def _penalty_distance(X: np.ndarray, L: Layout, kappa: float, d: np.ndarray, n: np.ndarray):
    """(ds (G, P, T), its gradient in p_i (G, P, T, 2)): the proximity penalty's distance
    sqrt(dx^2 + (kappa dy)^2); d and the unit normal n when kappa is 1."""
    if kappa == 1.0:
        return d, n
    p = X[:, :, 1:, :2]
    delta = p[:, L.pi] - p[:, L.pj]
    s2 = np.array([1.0, kappa * kappa])
    ds = np.sqrt(np.sum(s2 * delta**2, -1))
    return ds, s2 * delta / np.maximum(ds, 1e-9)[..., None]


def _constraints(S: Stack, X, U, Y, pairs: _Pairs) -> _Constraints:
    L, G = S.L, S.G
    M, T = L.M, L.N - 1
    ym = Y.reshape(G, T, M, 4).transpose(0, 2, 1, 3)
    fk, Ad, Bd, curv = dynamics.step_derivatives(X[:, :, :-1], U, ym, S.spec.dt)
    c = (X[:, :, 1:] - fk).transpose(0, 2, 1, 3).reshape(G, -1)
    eq_vals = np.concatenate([
        S.ones_eq,
        -Ad[:, :, 1:, L.a_ent[:, 0], L.a_ent[:, 1]].reshape(G, -1),
        -Bd[:, :, :, L.b_ent[:, 0], L.b_ent[:, 1]].reshape(G, -1),
    ], 1)
    n = pairs.n
    g, dlow, d2low, ko_geom = _inequalities(X, U, S, pairs.d, pairs.rsum, curvature=bool(S.spec.road.steps))
    G_parts = [n[..., 0].reshape(G, -1), n[..., 1].reshape(G, -1), -n[..., 0].reshape(G, -1), -n[..., 1].reshape(G, -1),
               -S.ones_mt, -dlow.reshape(G, -1), S.ones_mt]
    if ko_geom is not None:
        Ed, sq = ko_geom
        G_parts += [(Ed[..., 0] / sq).reshape(G, -1), (Ed[..., 1] / sq).reshape(G, -1)]
    G_parts.append(S.bound_sign)
    A_vals = np.concatenate([eq_vals, -np.concatenate(G_parts, 1)], 1)
    return _Constraints(c, g, eq_vals, A_vals, -curv, d2low, ko_geom)


def _hessian_parts(S: Stack, Q, R, MU, pairs: _Pairs, cons: _Constraints, rho: float) -> HessianParts:
    """Pieces of the Hessian of the Lagrangian P + y.c - mu.g (see Linearisation), each with
    the games on its leading axis."""
    L, G = S.L, S.G
    M, T = L.M, L.N - 1
    diag = np.zeros((G, L.nz))
    diag[:, L.ix[:, :, 1]] = Q[..., 1]
    diag[:, L.ix[:, -1, 2:4]] = Q[:, :, -1, 2:4]
    diag_exact = diag
    if S.spec.road.steps:
        # curvature of the rows py - r - lower(px) >= 0 where the edge bends (a ramp's
        # taper, an obstacle's step), weighted by -mu; exact model only, it has either sign
        r = L.rows
        start = r.collision + r.road_upper
        mu_low = MU[:, start: start + r.road_lower].reshape(G, M, T)
        diag_exact = diag.copy()
        diag_exact[:, L.ix[:, :, 0]] += mu_low * cons.d2low
    curv = cons.curv
    blk = curv[:, :, 1:].copy()
    idx = np.arange(4)
    blk[..., idx, idx] += np.concatenate([Q[:, :, :-1, 2:4], R.repeat(T - 1, 2)], -1)
    b0 = curv[:, :, 0, 2:, 2:].copy()
    b0[..., [0, 1], [0, 1]] += R[:, :, 0, :]
    pen_gn, pen_exact = _pair_hessians(L, MU, pairs)
    ko_hess = np.zeros((G, 0))
    if cons.ko_geom is not None:
        # keep-out rows sqrt(dp^T E dp) - 1 >= 0 of one player, weighted by -mu: (G, T, 2, 2)
        Ed, sq = cons.ko_geom
        r = L.rows
        start = r.collision + r.road_upper + r.road_lower
        mu_ko = MU[:, start: start + r.keep_out].reshape(Ed.shape[:3])
        hess = S.ko_shapes / sq[..., None, None] - Ed[..., :, None] * Ed[..., None, :] / sq[..., None, None] ** 3
        ko_hess = -np.sum(mu_ko[..., None, None] * hess, axis=1)
    jtj_v = np.concatenate([cons.eq_vals, np.zeros((G, 1))], 1)[:, L.jtj_src]  # (G, neq, 6)
    jtj = rho * jtj_v[..., :, None] * jtj_v[..., None, :]
    return HessianParts(diag, diag_exact, blk, b0, pen_gn, pen_exact, jtj, ko_hess)


def _pair_hessians(L: Layout, MU, pairs: _Pairs) -> tuple[np.ndarray, np.ndarray]:
    """(Gauss-Newton, exact) Hessians (G, P, T, 4, 4) of each pair's penalty and collision
    row over (p_i, p_j)."""
    n, d, gap, gs = pairs.n, pairs.d, pairs.gap, pairs.gs
    act = (gap > 0)[..., None]
    vvec = np.concatenate([gs, -gs], -1) * act  # (G, P, T, 4)
    pen_gn = 2.0 * vvec[..., :, None] * vvec[..., None, :]
    mu_col = MU[:, : L.rows.collision].reshape(gap.shape)
    # d2 ||dp|| = (I - n n^T) / d on dp = p_i - p_j; penalty weight -2 gap, constraint -mu
    Kt = (np.eye(2) - n[..., :, None] * n[..., None, :]) / np.maximum(d, 1e-9)[..., None, None]
    if pairs.lateral_scale == 1.0:
        Kt = Kt * (-2.0 * gap - mu_col)[..., None, None]
    else:
        # the penalty's distance has d2 ds = (S^2 - gs gs^T) / ds, S = diag(1, kappa)
        s2 = np.diag([1.0, pairs.lateral_scale ** 2])
        Ks = (s2 - gs[..., :, None] * gs[..., None, :]) / np.maximum(pairs.ds, 1e-9)[..., None, None]
        Kt = Kt * (-mu_col)[..., None, None] + Ks * (-2.0 * gap)[..., None, None]
    pen_exact = pen_gn.copy()
    pen_exact[..., :2, :2] += Kt
    pen_exact[..., 2:, 2:] += Kt
    pen_exact[..., :2, 2:] -= Kt
    pen_exact[..., 2:, :2] -= Kt
    return pen_gn, pen_exact
