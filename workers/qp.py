"""The QP subproblems of the SQP, solved by Clarabel's interior-point method (direct sparse API).

One persistent Clarabel solver per problem shape, its data updated in place for every later QP.
Workspaces are kept per thread (`workspaces`): a Clarabel solver is mutable state, updated on
every QP, and two threads that solved games of one shape at once would overwrite each other's.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse

from lucidgames.protocol.solution import SolverOptions

from .active_set import ActiveSetKKT
from .layout import Layout

QP_OK = {"Solved", "AlmostSolved"}
MAX_WORKSPACES = 32  # problem shapes and QP settings whose workspaces a thread keeps


class QP:
    """A Clarabel solver whose sparsity pattern is fixed, set up once per problem shape and
    updated in place for every later QP. Equilibration is off: Clarabel would keep the
    scaling of its first data, so a result would depend on which games came before; without
    it a reused workspace gives bit-identical results to a fresh one (tested)."""

    def __init__(self, L: Layout, pattern, options: SolverOptions):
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

    def _run(self, P_data, q, A_data, b, r) -> "QPResult":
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
        if str(sol.status) not in QP_OK:
            # a Clarabel solver that failed once goes on failing every QP it is updated
            # with: set up anew instead
            self.solver = None
        return QPResult(str(sol.status), np.asarray(sol.x), r * np.asarray(sol.z), sol.iterations)

    def solve(self, H_data, q, A_vals, b) -> "QPResult":
        L = self.L
        # each inequality row g + G d >= 0 divided by max(1, g): an equivalent QP in which
        # far-inactive rows (a car 30 m away) no longer set the interior point's scale
        r = np.ones(L.neq + L.nin)
        r[L.neq:] = 1.0 / np.maximum(1.0, b[L.neq:])
        return self._run(H_data, q, L.A.data(A_vals) * r[L.A.indices], r * b, r)


@dataclass(frozen=True)
class QPResult:
    status: str  # Clarabel's
    x: np.ndarray
    z: np.ndarray  # multipliers of [c-rows ; g-rows (; elastic rows)]
    iterations: int

    @property
    def ok(self) -> bool:
        return self.status in QP_OK


class ElasticQP(QP):
    """The QP with elastic slacks t >= 0 on the collision, road and keep-out rows,
    min ... + w sum(t) s.t. g + G d + t >= 0: always feasible, used when the plain QP is
    not (two cars too close to part within one step, say). The slack columns come last, so
    the CSC arrays are the plain ones with columns appended."""

    def __init__(self, L: Layout, options: SolverOptions):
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


_LOCAL = threading.local()  # this thread's workspaces: {key: (exact, convex, elastic, active set)}


def workspaces(L: Layout, options: SolverOptions) -> tuple[QP, QP, ElasticQP, ActiveSetKKT]:
    """This thread's (exact, convex, elastic) QP workspaces of a problem shape and the active-set
    KKT system of the exact model: a cache of setup work only, never shared between threads."""
    cache = getattr(_LOCAL, "workspaces", None)
    if cache is None:
        cache = _LOCAL.workspaces = {}
    key = (L.M, L.N, L.K, L.ko_player, options.qp_tolerance, options.qp_max_iterations, options.qp_refinement)
    ws = cache.get(key)
    if ws is None:
        if len(cache) > MAX_WORKSPACES:
            cache.clear()
        ws = cache[key] = (QP(L, L.HJ, options), QP(L, L.H, options), ElasticQP(L, options), ActiveSetKKT(L, L.HJ))
    return ws
