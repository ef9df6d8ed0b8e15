"""The weighted-potential problem of the game, evaluated and linearised in vectorised form.

P(z) = sum_v T^v / gamma^v + sum_{v<mu} sum_k max(0, eta (r^v + r^mu) - ||p^v_k - p^mu_k||)^2
subject to the dynamics c(z) = 0 and the inequalities g(z) >= 0 (pairwise collision disks,
road edges, keep-out regions, control and speed bounds). A local minimiser of P is a local
generalized Nash equilibrium of the game (see the README's solver section).

Decision vector z, knot-major: for k = 0..N-2 the block (u_k of every player, x_{k+1} of
every player), 6M entries. `Layout` holds every index and sparsity pattern for one problem
shape; it is built once per shape and cached.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy import sparse

from . import dynamics
from lucidgames.protocol.game import GameProblem


class _Pattern:
    """COO entries mapped onto a CSC pattern, duplicates summed by bincount."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], upper: bool):
        keep = rows <= cols if upper else np.ones(rows.shape, bool)
        self.keep = np.flatnonzero(keep) if upper else None
        rows, cols = rows[keep], cols[keep]
        key = cols.astype(np.int64) * shape[0] + rows
        uniq, self.slot = np.unique(key, return_inverse=True)
        self.nnz = uniq.size
        ucols, urows = np.divmod(uniq, shape[0])
        self.indices = urows.astype(np.int64)
        self.indptr = np.searchsorted(ucols, np.arange(shape[1] + 1)).astype(np.int64)
        self.shape = shape

    def data(self, vals: np.ndarray) -> np.ndarray:
        if self.keep is not None:
            vals = vals[self.keep]
        return np.bincount(self.slot, weights=vals, minlength=self.nnz)

    def matrix(self, vals: np.ndarray) -> sparse.csc_matrix:
        return sparse.csc_matrix((self.data(vals), self.indices, self.indptr), shape=self.shape)


@dataclass(frozen=True)
class RowCounts:
    """How the inequality rows are grouped, in order."""

    collision: int
    road_upper: int
    road_lower: int
    keep_out: int
    bounds: int


class Layout:
    """Indices and sparsity for M players, N knots and K keep-out regions on one player."""

    def __init__(self, M: int, N: int, K: int, ko_player: int):
        self.M, self.N, self.K, self.ko_player = M, N, K, ko_player
        T = N - 1
        self.nz = T * 6 * M
        k = np.arange(T)
        p = np.arange(M)
        base = (k * 6 * M)[None, :, None]
        self.iu = base + 2 * p[:, None, None] + np.arange(2)[None, None, :]  # (M, T, 2)
        self.ix = base + 2 * M + 4 * p[:, None, None] + np.arange(4)[None, None, :]  # (M, T, 4)
        self.pi, self.pj = np.triu_indices(M, 1)
        npair = self.pi.size
        self.neq = T * 4 * M
        self.rows = RowCounts(npair * T, M * T, M * T, K * T, 4 * M * T + 2 * M * T)
        r = self.rows
        self.nin = r.collision + r.road_upper + r.road_lower + r.keep_out + r.bounds
        self._build_jacobian_patterns()
        self._build_hessian_pattern()

    # --- equality rows: c[p, k] = x_{k+1} - f(x_k, u_k), row index (k*M + p)*4 + i
    def _build_jacobian_patterns(self):
        M, T = self.M, self.N - 1
        erow = ((np.arange(T)[None, :, None] * M + np.arange(M)[:, None, None]) * 4 + np.arange(4))
        self.erow = erow  # (M, T, 4)
        # x_{k+1}: +I
        r_id, c_id = erow.ravel(), self.ix.ravel()
        # x_k (k >= 1): -A, structural entries
        self.a_ent = np.array([(0, 0), (1, 1), (2, 2), (3, 3), (0, 2), (1, 2), (0, 3), (1, 3)])
        r_a = erow[:, 1:, self.a_ent[:, 0]]
        c_a = self.ix[:, :-1, self.a_ent[:, 1]]
        self.b_ent = np.array([(0, 0), (1, 0), (0, 1), (1, 1), (2, 0), (3, 1)])
        r_b = erow[:, :, self.b_ent[:, 0]]
        c_b = self.iu[:, :, self.b_ent[:, 1]]
        er = np.concatenate([r_id, r_a.ravel(), r_b.ravel()])
        ec = np.concatenate([c_id, c_a.ravel(), c_b.ravel()])
        # inequality rows g(z) >= 0, in the order of RowCounts
        ir, ic = [], []
        row = 0
        ixp = self.ix
        npair = self.pi.size
        rr = row + np.arange(npair * T).reshape(npair, T)
        for cols in (ixp[self.pi, :, 0], ixp[self.pi, :, 1], ixp[self.pj, :, 0], ixp[self.pj, :, 1]):
            ir.append(rr.ravel()); ic.append(cols.ravel())
        row += npair * T
        rr = row + np.arange(M * T).reshape(M, T)
        ir.append(rr.ravel()); ic.append(ixp[:, :, 1].ravel())
        row += M * T
        rr = row + np.arange(M * T).reshape(M, T)
        ir += [rr.ravel(), rr.ravel()]; ic += [ixp[:, :, 0].ravel(), ixp[:, :, 1].ravel()]
        row += M * T
        if self.K:
            rr = row + np.arange(self.K * T).reshape(self.K, T)
            q = self.ko_player
            for j in range(2):
                ir.append(rr.ravel()); ic.append(np.broadcast_to(ixp[q, :, j], (self.K, T)).ravel())
            row += self.K * T
        # bounds: yaw rate upper/lower, accel upper/lower, speed lower/upper
        self.bound_cols = np.concatenate([
            self.iu[:, :, 0].ravel(), self.iu[:, :, 0].ravel(),
            self.iu[:, :, 1].ravel(), self.iu[:, :, 1].ravel(),
            ixp[:, :, 3].ravel(), ixp[:, :, 3].ravel(),
        ])
        n = self.bound_cols.size
        ir.append(row + np.arange(n)); ic.append(self.bound_cols)
        m = M * T
        self.bound_sign = np.concatenate([-np.ones(m), np.ones(m), -np.ones(m), np.ones(m), np.ones(m), -np.ones(m)])
        # Clarabel rows: [c-rows ; g-rows], A = [Jc ; -G], b = [-c ; g]
        rows = np.concatenate([er, self.neq + np.concatenate(ir)])
        cols = np.concatenate([ec, np.concatenate(ic)])
        self.A = _Pattern(rows, cols, (self.neq + self.nin, self.nz), upper=False)
        self.A_rows, self.A_cols = rows, cols
        self.n_eq_entries = er.size
        self._eq_rows, self._eq_cols = er, ec

    def _build_hessian_pattern(self):
        rows, cols = [np.arange(self.nz)], [np.arange(self.nz)]
        # dynamics/tracking blocks over (psi_k, v_k, omega_k, a_k), k = 1..T-1
        bc = np.concatenate([self.ix[:, :-1, 2:4], self.iu[:, 1:, :]], axis=-1)  # (M, T-1, 4)
        rows.append(np.repeat(bc[..., :, None], 4, -1).ravel()); cols.append(np.repeat(bc[..., None, :], 4, -2).ravel())
        b0 = self.iu[:, 0, :]  # (M, 2)
        rows.append(np.repeat(b0[..., :, None], 2, -1).ravel()); cols.append(np.repeat(b0[..., None, :], 2, -2).ravel())
        pc = np.stack([self.ix[self.pi, :, 0], self.ix[self.pi, :, 1], self.ix[self.pj, :, 0], self.ix[self.pj, :, 1]], -1)
        rows.append(np.repeat(pc[..., :, None], 4, -1).ravel()); cols.append(np.repeat(pc[..., None, :], 4, -2).ravel())
        # rho * Jc^T Jc: every equality row has at most 6 entries; pad rows to 6
        er, ec = self._eq_rows, self._eq_cols
        order = np.argsort(er, kind="stable")
        counts = np.bincount(er, minlength=self.neq)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(er.size) - np.repeat(start, counts)
        self.jtj_src = np.full((self.neq, 6), er.size, dtype=np.int64)  # er.size -> padded zero
        self.jtj_src[er[order], pos] = order
        pc_ = np.zeros((self.neq, 6), dtype=np.int64)
        pc_[er[order], pos] = ec[order]
        rows.append(np.repeat(pc_[:, :, None], 6, -1).ravel()); cols.append(np.repeat(pc_[:, None, :], 6, -2).ravel())
        # (px, py) of the keep-out player at every knot: the ellipses' curvature (exact model)
        if self.K:
            pp = self.ix[self.ko_player, :, 0:2]  # (T, 2)
            rows.append(np.repeat(pp[:, :, None], 2, -1).ravel()); cols.append(np.repeat(pp[:, None, :], 2, -2).ravel())
        n_convex = 4  # diagonal, dynamics blocks, first controls, pair blocks
        self.H = _Pattern(np.concatenate(rows[:n_convex]), np.concatenate(cols[:n_convex]), (self.nz, self.nz), upper=True)
        self.HJ = _Pattern(np.concatenate(rows), np.concatenate(cols), (self.nz, self.nz), upper=True)

    # --- packing
    def unpack(self, z: np.ndarray, x0: np.ndarray):
        X = np.empty((self.M, self.N, 4))
        X[:, 0] = x0
        X[:, 1:] = z[self.ix]
        return X, z[self.iu]

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        z = np.empty(self.nz)
        z[self.ix] = X[:, 1:]
        z[self.iu] = U
        return z


def shift_duals(y: np.ndarray, mu: np.ndarray, n_knots: int, knots: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Multipliers of a solution shifted `knots` knots forward, like its controls: y (M, N-1, 4);
    every inequality group is laid out (rows, N-1) with the knot last, so mu (n_in,) is too."""
    m = mu.reshape(-1, n_knots - 1)
    for _ in range(knots):
        y = np.concatenate([y[:, 1:], y[:, -1:]], 1)
        m = np.concatenate([m[:, 1:], m[:, -1:]], 1)
    return y, m.ravel()


@lru_cache(maxsize=64)
def layout_for(M: int, N: int, K: int = 0, ko_player: int = 0) -> Layout:
    return Layout(M, N, K, ko_player)


def layout_of(problem: GameProblem) -> Layout:
    ko = problem.keep_out
    K = 0 if ko is None else ko.centers.shape[0]
    return layout_for(problem.spec.n_players, problem.spec.n_knots, K, 0 if ko is None else ko.player)


@dataclass(frozen=True)
class Evaluation:
    """Potential value, equality residuals c (neq,) and inequality values g (nin,)."""

    value: float
    c: np.ndarray
    g: np.ndarray


class Linearisation:
    """Values and derivatives at one point. A_vals are the entries of [Jc ; -G] in Layout.A
    order; the Hessian models (CSC data, upper triangle) are built on demand."""

    def __init__(self, L: Layout, value, grad, c, g, A_vals, parts: dict, hessian_floor: float):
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
        diag = (1.0 - keep) * p["diag"] + keep * p["diag_exact"]
        pen = (1.0 - keep) * p["pen_gn"] + keep * p["pen_exact"]
        return self.L.HJ.data(np.concatenate([diag, p["blk"].ravel(), p["b0"].ravel(), pen.ravel(),
                                              p["jtj"].ravel(), keep * p["ko"].ravel()]))

    @cached_property
    def H_convex(self) -> np.ndarray:
        """Layout.H data: every block made positive semidefinite on its own."""
        p = self._p
        return self.L.H.data(np.concatenate([p["diag"], _psd_clip(p["blk"], self._floor).ravel(),
                                             _psd_clip(p["b0"], self._floor).ravel(), p["pen_gn"].ravel()]))


class _Stack:
    """G problems of one shape solved together: their common spec and layout, and their
    per-game data stacked on a leading axis: x0 (G, M, 4), theta (G, M, 3), relaxation
    (three arrays (G, ., N-1) or None), keep-out centres (G, K, N-1, 2) and shapes
    (G, K, N-1, 2, 2) or None."""

    def __init__(self, problems: Sequence[GameProblem]):
        p0 = problems[0]
        self.spec, self.L, self.G = p0.spec, layout_of(p0), len(problems)
        self.x0 = np.stack([p.x0 for p in problems])
        self.theta = np.stack([p.theta for p in problems])
        relax = [p.relaxation for p in problems]
        self.relaxation = None if relax[0] is None else [np.stack(parts) for parts in zip(*relax)]
        ko = p0.keep_out
        self.ko_player = None if ko is None else ko.player
        self.ko_centers = None if ko is None else np.stack([p.keep_out.centers for p in problems])
        self.ko_shapes = None if ko is None else np.stack([p.keep_out.shapes for p in problems])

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


def _weights(S: _Stack):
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


def _pair_geometry(X: np.ndarray, S: _Stack):
    L = S.L
    p = X[:, :, 1:, :2]
    delta = p[:, L.pi] - p[:, L.pj]  # (G, P, T, 2)
    d = np.sqrt(np.sum(delta**2, -1))
    n = delta / np.maximum(d, 1e-9)[..., None]
    r = np.asarray(S.spec.radii)
    rsum = (r[L.pi] + r[L.pj])[:, None]
    return d, n, rsum


def _inequalities(X: np.ndarray, U: np.ndarray, S: _Stack, d, rsum, curvature=False):
    spec, G = S.spec, S.G
    r = np.asarray(spec.radii)[:, None]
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


def evaluate(problem: GameProblem, z: np.ndarray) -> Evaluation:
    return evaluate_many([problem], z[None])[0]


def evaluate_many(problems: Sequence[GameProblem], Z: np.ndarray) -> list[Evaluation]:
    """Potential value, c and g of problems of one `stack_key` at Z (G, nz)."""
    S = _Stack(problems)
    X, U = S.unpack(Z)
    Q, R, ref = _weights(S)
    e = X[:, :, 1:] - ref[:, :, None, :]
    val = 0.5 * np.sum(Q * e * e, axis=(1, 2, 3)) + 0.5 * np.sum(R * U * U, axis=(1, 2, 3))
    d, n, rsum = _pair_geometry(X, S)
    eta = S.spec.weights.eta
    ds, _ = _penalty_distance(X, S.L, S.spec.weights.lateral_scale, d, n)
    val = val + np.sum(np.maximum(0.0, eta * rsum - ds) ** 2, axis=(1, 2))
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
              hessian_floor: float, rho: float) -> Linearisation:
    """Everything one SQP iteration needs at z, with multipliers y (neq,) and mu (nin,)."""
    return linearise_many([problem], z[None], y[None], mu[None], hessian_floor, rho)[0]


def linearise_many(problems: Sequence[GameProblem], Z: np.ndarray, Y: np.ndarray, MU: np.ndarray,
                   hessian_floor: float, rho: float) -> list[Linearisation]:
    """`linearise` of G problems of one `stack_key` at once, Z (G, nz), Y (G, neq), MU
    (G, nin): one pass of numpy calls over the stacked arrays instead of one per game, whose
    overhead is most of a small game's linearisation. Each game's values are those it gets
    alone."""
    S = _Stack(problems)
    X, U = S.unpack(Z)
    Q, R, ref = _weights(S)
    val, grad, pairs = _cost(S, X, U, Q, R, ref)
    cons = _constraints(S, X, U, Y, pairs)
    parts = _hessian_parts(S, Q, R, MU, pairs, cons, rho)
    return [Linearisation(S.L, float(val[i]), grad[i], cons.c[i], cons.g[i], cons.A_vals[i],
                          {k: v[i] for k, v in parts.items()}, hessian_floor) for i in range(S.G)]


def _cost(S: _Stack, X, U, Q, R, ref) -> tuple[np.ndarray, np.ndarray, _Pairs]:
    """The potential's values (G,) and gradients (G, nz): tracking, control effort and
    proximity penalty."""
    L = S.L
    e = X[:, :, 1:] - ref[:, :, None, :]
    val = 0.5 * np.sum(Q * e * e, axis=(1, 2, 3)) + 0.5 * np.sum(R * U * U, axis=(1, 2, 3))
    grad = np.zeros((S.G, L.nz))
    grad[:, L.ix] = Q * e
    grad[:, L.iu] = R * U
    d, n, rsum = _pair_geometry(X, S)
    kappa = S.spec.weights.lateral_scale
    ds, gs = _penalty_distance(X, L, kappa, d, n)
    gap = np.maximum(0.0, S.spec.weights.eta * rsum - ds)  # (G, P, T)
    val = val + np.sum(gap**2, axis=(1, 2))
    gp = -2.0 * gap[..., None] * gs  # d pen / d p_i
    every = slice(None)
    np.add.at(grad, (every, L.ix[L.pi, :, 0:2]), gp)
    np.add.at(grad, (every, L.ix[L.pj, :, 0:2]), -gp)
    return val, grad, _Pairs(d, n, rsum, gap, ds, gs, kappa)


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


def _constraints(S: _Stack, X, U, Y, pairs: _Pairs) -> _Constraints:
    L, G = S.L, S.G
    M, T = L.M, L.N - 1
    ym = Y.reshape(G, T, M, 4).transpose(0, 2, 1, 3)
    fk, Ad, Bd, curv = dynamics.step_derivatives(X[:, :, :-1], U, ym, S.spec.dt)
    c = (X[:, :, 1:] - fk).transpose(0, 2, 1, 3).reshape(G, -1)
    eq_vals = np.concatenate([
        np.ones((G, L.neq)),
        -Ad[:, :, 1:, L.a_ent[:, 0], L.a_ent[:, 1]].reshape(G, -1),
        -Bd[:, :, :, L.b_ent[:, 0], L.b_ent[:, 1]].reshape(G, -1),
    ], 1)
    n = pairs.n
    g, dlow, d2low, ko_geom = _inequalities(X, U, S, pairs.d, pairs.rsum, curvature=bool(S.spec.road.steps))
    G_parts = [n[..., 0].reshape(G, -1), n[..., 1].reshape(G, -1), -n[..., 0].reshape(G, -1), -n[..., 1].reshape(G, -1),
               -np.ones((G, M * T)), -dlow.reshape(G, -1), np.ones((G, M * T))]
    if ko_geom is not None:
        Ed, sq = ko_geom
        G_parts += [(Ed[..., 0] / sq).reshape(G, -1), (Ed[..., 1] / sq).reshape(G, -1)]
    G_parts.append(np.broadcast_to(L.bound_sign, (G, L.bound_sign.size)))
    A_vals = np.concatenate([eq_vals, -np.concatenate(G_parts, 1)], 1)
    return _Constraints(c, g, eq_vals, A_vals, -curv, d2low, ko_geom)


def _hessian_parts(S: _Stack, Q, R, MU, pairs: _Pairs, cons: _Constraints, rho: float) -> dict:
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
    return {"diag": diag, "diag_exact": diag_exact, "blk": blk, "b0": b0, "pen_gn": pen_gn, "pen_exact": pen_exact,
            "jtj": jtj, "ko": ko_hess}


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
