"""Solver options, status and the named result of a game solve."""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import numpy as np


class SolveStatus(str, enum.Enum):
    SOLVED = "solved"
    MAX_ITERATIONS = "max_iterations"
    LINE_SEARCH_FAILED = "line_search_failed"
    QP_FAILED = "qp_failed"
    TIME_LIMIT = "time_limit"  # stopped at SolverOptions.time_limit_s, unconverged


@dataclass(frozen=True)
class SolverOptions:
    """Every tolerance and limit of the SQP, with its default."""

    max_iterations: int = 60
    tol_stationarity: float = 1e-5  # inf-norm of the potential's Lagrangian gradient / max(1, inf-norm of its gradient)
    tol_feasibility: float = 1e-6  # [m] or [rad], [m/s]: largest constraint violation
    tol_complementarity: float = 1e-6
    hessian_floor: float = 1e-4  # smallest eigenvalue kept in each convexified block
    exact_switch: float = 1e-1  # use the exact Hessian after a full step with l1 violation below this (relative)
    skip_failed_exact: bool = True
    elastic_weight: float = 1e2  # l1 weight of the elastic slacks, times max(1, |grad P|_inf)
    # share of the concave curvature of the pair terms and keep-out rows in the exact model,
    # in [0, 1]: 1 exact (quadratic convergence), 0 Gauss-Newton there (linear convergence,
    # but Clarabel fails far less often on the QPs)
    pair_curvature: float = 1.0
    augmentation: float = 1e3  # rho of the rho * Jc^T Jc term added to the exact Hessian
    local_acceptance: float = 0.5  # take a full exact step that multiplies the KKT residual by at most this (1: never)
    merit_penalty_init: float = 10.0
    armijo: float = 1e-4
    backtrack: float = 0.5
    min_step: float = 1e-6
    qp_tolerance: float = 1e-8  # Clarabel gap and feasibility tolerances (the finest, if adaptive), 100x below tol_feasibility
    qp_adaptive: bool = True  # QP tolerance follows the KKT residual (see qp_forcing)
    qp_forcing: float = 1e-2  # QP tolerance = this times the KKT residual, at least qp_tolerance
    qp_max_iterations: int = 100
    qp_refinement: bool = False  # Clarabel's iterative refinement of each KKT solve
    # linear solves on the predicted active set before an exact QP goes to Clarabel (0: never;
    # see workers/active_set.py)
    qp_active_set_tries: int = 8
    certify: bool = False  # compute per-player KKT residuals and best-response gaps
    # [s] of wall time: the SQP stops with status time_limit after the iteration that passes
    # it (a game's budget, so that a hung or slow solve costs a known time)
    time_limit_s: float = 10.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "qp_active_set_tries":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                    raise ValueError(f"SolverOptions.qp_active_set_tries: must be an integer >= 0, got {v!r}")
            elif f.name == "pair_curvature":
                if not 0.0 <= v <= 1.0:
                    raise ValueError(f"SolverOptions.pair_curvature: must be in [0, 1], got {v}")
            elif f.type in ("int", "float") and (not np.isfinite(v) or v <= 0):
                raise ValueError(f"SolverOptions.{f.name}: must be positive and finite, got {v}")

    @classmethod
    def from_mapping(cls, values: dict) -> "SolverOptions":
        """Build from a plain mapping; unknown names are an error that names them."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown solver option(s) {unknown}; known: {sorted(known)}")
        out = {}
        for k, v in values.items():
            typ = known[k].type
            if typ == "bool":
                if not isinstance(v, bool):
                    raise ValueError(f"solver option {k}: expected a boolean, got {v!r}")
            elif typ == "int":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) :
                    raise ValueError(f"solver option {k}: expected an integer, got {v!r}")
                v = int(v)
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                    raise ValueError(f"solver option {k}: expected a number, got {v!r}")
                v = float(v)
            out[k] = v
        return cls(**out)

    def to_mapping(self, changed_only: bool = False) -> dict:
        """Every option by name; with changed_only, those that differ from the defaults (what
        goes on the wire: a peer of an older version, which refuses names it does not know,
        then still takes every request that leaves the newer options at their defaults)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        if changed_only:
            out = {k: v for k, v in out.items() if v != getattr(_DEFAULTS, k)}
        return out


_DEFAULTS = SolverOptions()


@dataclass(frozen=True)
class GameSolution:
    """Result of `solve_game`.

    X (M, N, 4), U (M, N-1, 2); dual_dynamics (M, N-1, 4) multipliers of the potential
    problem's dynamics; dual_inequality (n_in,) >= 0. Certificates (None unless requested):
    kkt_residual (M,) each player's own stationarity residual, relative; best_response_gap
    (M,) relative cost decrease when that player re-optimises alone.
    """

    status: SolveStatus
    X: np.ndarray
    U: np.ndarray
    dual_dynamics: np.ndarray
    dual_inequality: np.ndarray
    iterations: int
    qp_iterations: int
    solve_time_s: float
    stationarity: float
    max_violation: float
    min_clearance_m: float
    potential: float
    active_set_steps: int = 0  # exact QPs solved on the predicted active set, not by Clarabel
    kkt_residual: np.ndarray | None = None
    best_response_gap: np.ndarray | None = None

    @property
    def solved(self) -> bool:
        return self.status is SolveStatus.SOLVED
