"""The SQP's QP solved as one sparse linear system on a predicted active set.

Near a solution the QP's active set is the previous iterate's (`predicted_active`: the rows
at their bound that carry a multiplier), so its solution is that of the equality-constrained
QP

    [H   A_a^T] [d]   [-q ]
    [A_a   0  ] [z] = [b_a],    A_a = the dynamics rows and the predicted active rows,

one LDL factorisation where the interior point spends one per iteration (7-9 of them).
The point is taken only once it is proved to be the QP's solution: every other row
satisfied (b - A d >= 0), every active row's multiplier >= 0, and the inertia of the
matrix (as many negative pivots as rows) says H is positive definite on the active rows'
null space, so the point is the QP's minimiser and not a saddle. A wrong guess is mended
by adding the violated rows and dropping the negative multipliers, up to a given number of
tries; if that does not settle it, the caller solves the QP with Clarabel.

The matrix has one fixed pattern per problem shape (every inequality row is in it; a row
left out has its entries zeroed and -1 on its diagonal, so its multiplier is 0), so
QDLDL's symbolic analysis (AMD ordering, elimination tree) is done once per shape and
each solve is a numeric refactorisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qdldl
from scipy import sparse

from .layout import Layout, Pattern

# [-] diagonal regularisation of the constraint block (quasi-definite LDL needs it for
# degenerate active rows) and of H; both act like Clarabel's static regularisation
_DELTA = 1e-9
# [-] a row is violated, or a multiplier negative, beyond these (scaled by the row's size)
_FEAS_TOL = 1e-9
_DUAL_TOL = 1e-9
# a row is guessed active with a multiplier above _ACTIVE_MU times the largest and a value
# below _ACTIVE_GAP ([m], [m/s], [rad/s] or [m/s^2]: the row's units). An inexact QP leaves
# small multipliers on slack rows: on the loop's sigma-point games 9 guesses in 10 were
# right (or mended) this way, 2 in 10 from the multipliers' support alone.
_ACTIVE_MU = 1e-3
_ACTIVE_GAP = 1e-2


def predicted_active(mu: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(nin,) bool: the inequality rows g >= 0 with multipliers mu (nin,) guessed active;
    with no multiplier known (all zero: a warm start from a plan alone), the tight rows."""
    if not np.any(mu > 0.0):
        return g < _ACTIVE_GAP
    return (mu > _ACTIVE_MU * max(1.0, float(np.max(mu, initial=0.0)))) & (g < _ACTIVE_GAP)


@dataclass(frozen=True)
class ActiveSetResult:
    """x (nz,) the step; z (neq + nin,) multipliers in Clarabel's sign (z >= 0 on the
    inequality rows, P x + q + A^T z = 0); tries: linear solves used."""

    x: np.ndarray
    z: np.ndarray
    tries: int


class ActiveSetKKT:
    """The fixed-pattern KKT matrix of one problem shape and its QDLDL factorisation."""

    def __init__(self, L: Layout, hessian):
        self.L = L
        nz, m = L.nz, L.neq + L.nin
        n = nz + m
        h_cols = np.repeat(np.arange(nz), np.diff(hessian.indptr))
        a_cols = np.repeat(np.arange(nz), np.diff(L.A.indptr))
        rows = np.concatenate([hessian.indices, a_cols, nz + np.arange(m)])
        cols = np.concatenate([h_cols, nz + L.A.indices, nz + np.arange(m)])
        self.K = Pattern(rows, cols, (n, n), upper=False)
        self.h_diag = np.flatnonzero(hessian.indices == h_cols)  # H data slots on the diagonal
        self.a_row = L.A.indices  # row of each A data entry (CSC order)
        self.n, self.m = n, m
        self.solver = self.matrix = None

    def _factor(self, H_data, A_data, active):
        L = self.L
        h = H_data.copy()
        h[self.h_diag] += _DELTA
        keep = np.ones(self.m, bool)
        keep[L.neq:] = active
        diag = np.where(keep, -_DELTA, -1.0)
        vals = np.concatenate([h, A_data * keep[self.a_row], diag])
        if self.solver is None:
            self.matrix = sparse.csc_matrix((self.K.data(vals), self.K.indices, self.K.indptr), shape=(self.n, self.n))
            self.solver = qdldl.Solver(self.matrix, upper=True)
        else:
            self.matrix.data[:] = self.K.data(vals)  # the pattern is fixed: values in place
            self.solver.update(self.matrix, upper=True)
        return keep

    def _inertia_ok(self) -> bool:
        """As many negative pivots as constraint rows in the last factorisation: H positive
        definite on the null space of its active rows."""
        _, D, _ = self.solver.factors()
        return int(np.count_nonzero(D < 0)) == self.m

    def solve(self, H_data, q, A_vals, b, active, tries: int) -> ActiveSetResult | None:
        """The QP min 1/2 d'Hd + q'd s.t. A d = b (dynamics rows), A d <= b (the rest) for
        H_data in the Hessian pattern, A_vals in Layout.A's COO order, the initial guess
        active (nin,) bool; None when no guess in `tries` proved to be its solution."""
        L = self.L
        A_data = L.A.data(A_vals)
        scale = np.maximum(1.0, np.abs(b[L.neq:]))
        active = active.copy()
        for t in range(1, tries + 1):
            keep = self._factor(H_data, A_data, active)
            rhs = np.concatenate([-q, np.where(keep, b, 0.0)])
            sol = self.solver.solve(rhs)
            x, z = sol[: L.nz], sol[L.nz:]
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
                return None
            slack = b[L.neq:] - np.bincount(L.A_rows, A_vals * x[L.A_cols], minlength=self.m)[L.neq:]
            zi = z[L.neq:]
            violated = ~active & (slack < -_FEAS_TOL * scale)
            negative = active & (zi < -_DUAL_TOL * max(1.0, float(np.max(np.abs(zi), initial=0.0))))
            if not violated.any() and not negative.any():
                # the inertia is read only here (reading the factors costs a fifth of a
                # try): a guess on the way may be a saddle, the answer may not
                if not self._inertia_ok():
                    return None
                z = z.copy()
                z[L.neq:] = np.where(active, np.maximum(zi, 0.0), 0.0)
                return ActiveSetResult(x, z, t)
            active = (active | violated) & ~negative
        return None
