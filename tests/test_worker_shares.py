"""A worker's time shared between the scenes that send it games: heavy requests within every
limit, from a session of its own, cost another scene's coordinator at most a round or two."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.messages import LIMITS, GameJob, SolveRequest, encode_solve_request
from lucidgames.protocol.session import make_config
from lucidgames.protocol.solution import SolverOptions
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.workers.lockstep import Lockstep
from lucidgames.workers.shares import Shares
from lucidgames.workers.worker import MAX_QUEUED
from tests.test_worker_pool import _jobs
from tests.zenoh_helpers import free_endpoint, host_session, unique_namespace, workers

HONEST_BUDGET_S = 3.0  # [s] each honest game's time limit: 25 ms alone, 11 s behind the heavy ones unshared


def _heavy_jobs(n: int) -> tuple[GameJob, ...]:
    """Games at every request limit: the most players and knots, the finest tolerances, the
    most iterations and the longest budget."""
    sc = make_scenario("overtaking", 4, 0)
    M = LIMITS.max_players
    spec = dataclasses.replace(sc.spec, n_knots=LIMITS.max_knots, radii=(sc.spec.radii[0],) * M)
    fine = LIMITS.min_tolerance
    opts = SolverOptions(tol_stationarity=fine, tol_feasibility=fine, tol_complementarity=fine, qp_tolerance=fine,
                         max_iterations=LIMITS.max_iterations, time_limit_s=LIMITS.max_time_s)
    x0 = np.array([[12.0 * i, 1.0 + 3.0 * (i % 3), 0.0, 20.0] for i in range(M)])
    theta = np.array([sc.theta[i % 4] for i in range(M)])
    return tuple(GameJob(f"h{k}", GameProblem(spec, x0 + 0.01 * k, theta), options=opts) for k in range(n))


@pytest.mark.slow  # a worker process and Zenoh sessions
def test_heavy_in_limit_requests_from_one_session_leave_another_scenes_games_their_budget():
    ns, ep = unique_namespace(), free_endpoint()
    heavy = encode_solve_request(SolveRequest("heavy", _heavy_jobs(LIMITS.max_games), urgent=True))
    honest = [dataclasses.replace(j, options=SolverOptions(time_limit_s=HONEST_BUDGET_S)) for j in _jobs(4, players=3)]
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns, requester="honest") as d, \
            zenoh.open(make_config(connect=[ep])) as attacker:
        assert d.wait_for_workers(1, 30.0)
        (wid,) = d.live_workers()
        answers = []
        handlers = [attacker.get(keys.worker_solve(ns, wid, "heavy"), zenoh.handlers.Callback(answers.append),
                                 payload=heavy, timeout=60.0) for _ in range(MAX_QUEUED)]
        time.sleep(2.0)  # the worker is well into the heavy games
        t0 = time.monotonic()
        rep = d.solve(honest)
        took = time.monotonic() - t0
        heavy_answered = len(answers)
        del handlers
    assert heavy_answered < MAX_QUEUED * LIMITS.max_games  # the attack was still on
    assert rep.failed == 0 and all(rep.results[j.id].status == "solved" for j in honest)
    assert took < HONEST_BUDGET_S, took


def test_the_requester_with_the_least_worker_time_has_the_next_round_and_a_new_one_comes_first():
    """Start-time fair queueing, on the clock the rounds measure: after `heavy` has had rounds,
    a requester that comes in has every round until it has had as much, less the credit."""
    order = []

    class Timed(Lockstep):
        def __init__(self, who):
            super().__init__()
            self.who, self.left = who, 0

        def __len__(self):
            return self.left

        def round(self):
            order.append(self.who)
            self.left -= 1
            time.sleep(0.02 if self.who == "heavy" else 0.002)

    shares = Shares(lambda: None)
    for who, rounds in (("heavy", 30),):
        sh = shares.of(who)
        sh.pool, sh.urgent = Timed(who), Timed(who)
        sh.pool.left = rounds
    for _ in range(5):
        shares.round()
    light = shares.of("light")
    light.pool, light.urgent = Timed("light"), Timed("light")
    light.pool.left = 10
    for _ in range(12):
        shares.round()
    # light starts from the clock less 50 ms: it has every round until its 10 games' 20 ms are
    # done, where heavy's next one waits (each heavy round is 20 ms, each light one 2 ms)
    assert order[:5] == ["heavy"] * 5 and order[5:15] == ["light"] * 10 and order[15:] == ["heavy"] * 2
