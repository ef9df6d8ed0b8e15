"""The layout of the game's decision vector and the sparsity of its derivatives.

Decision vector z, knot-major: for k = 0..N-2 the block (u_k of every player, x_{k+1} of
every player), 6M entries. `Layout` holds every index and sparsity pattern for one problem
shape; it is built once per shape and cached (`layout_of`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import sparse

from lucidgames.protocol.game import GameProblem


class Pattern:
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
        self.A = Pattern(rows, cols, (self.neq + self.nin, self.nz), upper=False)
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
        self.H = Pattern(np.concatenate(rows[:n_convex]), np.concatenate(cols[:n_convex]), (self.nz, self.nz), upper=True)
        self.HJ = Pattern(np.concatenate(rows), np.concatenate(cols), (self.nz, self.nz), upper=True)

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
