"""The measurement update relinearised about its own posterior (`EstimatorOptions.relinearizations`).

With narrow sigma points the unscented update regresses the games over a small neighbourhood of
the prior; where the observation pulls the belief past them the regression is extrapolated,
and in the interactive scenarios the belief goes confidently wrong. Each relinearisation plays
the sigma points of the newest posterior from the same state, warm-started from the games of
the last batch, and updates the step's prior again by the regression over them (iterated
posterior linearisation). It runs only where the posterior lies beyond the last batch's reach;
the games are counted in the step's report, and a batch that fails leaves the update before it."""

from __future__ import annotations

from lucidgames.services.dispatch.report import BatchReport, merge_reports
from lucidgames.services.estimation.estimator import EstimatorStep, SigmaBatch


def relinearized(ctx, b: SigmaBatch, step: EstimatorStep, rep: BatchReport) -> tuple[EstimatorStep, BatchReport]:
    """(the update after its relinearisations, the step's report with their games); ctx: the
    step's `StepContext`, b and rep the step's sigma-point batch and its report."""
    est = ctx.estimator
    last, results = b, rep.results
    for k in range(1, est.opts.relinearizations + 1):
        nb = est.relinearized(last, step, results, k)
        if nb is None:
            break
        r = ctx.games.solve(list(nb.jobs), ctx.clock.games_due)
        rep = merge_reports(rep, r)
        nxt = est.finish_relinearized(b, nb, r.results, ctx.x, ctx.x_var, step)
        if nxt is None:
            break
        last, results, step = nb, r.results, nxt
    return step, rep
