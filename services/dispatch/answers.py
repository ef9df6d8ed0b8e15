"""A worker's answer is a claim: checked against its game before it is used.

The dispatcher checks the form of every answer and certifies those that matter and a sample of
the rest: every answer of a worker until it has given `TRUST_AFTER` good ones, every answer a
plan waits for, every one far from its warm start (`moves_far`), and one in `1 / CERTIFY_SHARE`
of the others at random, so that a worker that lies is caught at its first answers and a lie
that would move anything far is caught where it is told.

An answer must fit its game (shapes, finite values, the game's initial state, controls within
the bounds). One that says "solved" must be an equilibrium: the KKT residuals of the potential
problem at the returned point and multipliers (one linearisation) within a margin of the
tolerances it was solved to. One that says it is not solved must be off the dynamics by no more than the
violation it claims (or `UNSOLVED_DYNAMICS_M`), since an unconverged plan may be followed when
that violation is small.
"""

from __future__ import annotations

import numpy as np

from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.workers import dynamics
from lucidgames.workers.solver import kkt_at

TRUST_AFTER = 8  # answers of a worker certified before it is sampled
CERTIFY_SHARE = 0.125  # of a trusted worker's answers, certified at random
MARGIN = 2.0  # a certificate recomputed here may read up to this times the worker's tolerance
UNSOLVED_DYNAMICS_M = 0.1  # [m] largest dynamics residual of an unconverged answer
# [m] a solved answer whose positions are this far from its warm start's, at some knot, is
# certified whoever sent it: used, it would move a prediction, a sigma point or a plan that far
FAR_M = 0.5


def moves_far(job: GameJob, r: GameResult) -> bool:
    """Whether the answer's positions (M, N, 2) leave its warm start's by more than FAR_M at
    some knot, or the game had no warm start (so nothing bounds how far it moves)."""
    if job.warm_start is None or r.X is None:
        return True
    warm = np.asarray(job.warm_start[0], float)
    if warm.shape != r.X.shape:
        return True
    return bool(np.max(np.linalg.norm(r.X[..., :2] - warm[..., :2], axis=-1)) > FAR_M)


def check_answer(job: GameJob, r: GameResult, certify: bool = True) -> str | None:
    """Why the answer cannot be used, or None; without `certify` a solved answer's KKT
    residuals are not recomputed (they cost a linearisation, 0.3-0.4 ms)."""
    if r.status == "error":
        return None  # a failure, handled as one
    p, spec = job.problem, job.problem.spec
    M, N = spec.n_players, spec.n_knots
    if r.X is None or r.U is None or r.X.shape != (M, N, 4) or r.U.shape != (M, N - 1, 2):
        return f"trajectories of shapes {getattr(r.X, 'shape', None)} and {getattr(r.U, 'shape', None)}, expected {(M, N, 4)} and {(M, N - 1, 2)}"
    if not (np.all(np.isfinite(r.X)) and np.all(np.isfinite(r.U))):
        return "NaN or infinite values in the trajectories"
    if np.max(np.abs(r.X[:, 0] - p.x0)) > 1e-6:
        return "the trajectories do not start at the game's initial state"
    # a solved answer meets the bounds to its feasibility tolerance; an iterate stopped early (at
    # its budget, say) may be off them and off the dynamics, and says so in its largest
    # violation, by which the coordinator judges whether to follow it: the claim is what is checked
    claimed = r.max_violation if np.isfinite(r.max_violation) else 0.0
    slack = MARGIN * job.options.tol_feasibility + 1e-6
    if r.status != "solved":
        slack = max(slack, MARGIN * claimed + 1e-6)
    b = spec.bounds
    if np.max(np.abs(r.U[..., 0])) > b.yaw_rate_max + slack or np.min(r.U[..., 1]) < b.accel_min - slack \
            or np.max(r.U[..., 1]) > b.accel_max + slack:
        return "controls outside the bounds, by more than it claims"
    if r.status != "solved":
        residual = np.max(np.abs(r.X[:, 1:] - dynamics.step(r.X[:, :-1], r.U, spec.dt)))
        if residual <= max(UNSOLVED_DYNAMICS_M, MARGIN * claimed + 1e-6):
            return None
        return f"off the dynamics by {residual:.3g} m, more than the {claimed:.3g} m it claims"
    if not certify:
        return None
    if r.dual_dynamics is None or r.dual_inequality is None:
        return "a solved answer without its multipliers cannot be certified"
    try:
        stat, feas, comp = kkt_at(p, r.X, r.U, r.dual_dynamics, r.dual_inequality, job.options)
    except ValueError as exc:
        return f"cannot be certified: {exc}"
    o = job.options
    if not (stat <= MARGIN * o.tol_stationarity and feas <= MARGIN * o.tol_feasibility + 1e-9
            and comp <= MARGIN * o.tol_complementarity + 1e-12):
        return f"not an equilibrium: KKT residuals {stat:.3g}, {feas:.3g}, {comp:.3g}"
    return None
