"""The worker pool over real Zenoh sessions and real worker processes on loopback."""

import contextlib
import os
import queue
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from lucidgames.protocol import codec, keys
from lucidgames.protocol.messages import (BUSY_PREFIX, PROTOCOL_VERSION, REFUSAL_PREFIX, GameJob, SolveReply,
                                         SolveRequest, decode_solve_reply, encode_solve_reply,
                                         encode_solve_request)
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.dispatch.report import DispatchOptions
from lucidgames.services.tools.faults import impostor_results
from lucidgames.services.scene.scenarios import make_scenario
from tests.zenoh_helpers import free_endpoint, host_session, unique_namespace, workers
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.solver import solve_game
from lucidgames.protocol.session import make_config
from lucidgames.workers.worker import MAX_QUEUED, MAX_SOLVING, answer_request

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker processes
GET_TIMEOUT_S = 20.0


def _jobs(n, players=3, scenario="merging"):
    out = []
    for seed in range(n):
        sc = make_scenario(scenario, players, seed)
        out.append(GameJob(f"g{seed}", GameProblem(sc.spec, sc.x0, sc.theta)))
    return out


def test_batch_on_two_workers_equals_in_process():
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(6)
    with host_session(ep) as s, workers(2, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(2, 30.0)
        rep = d.solve(jobs)
    assert rep.failed == 0 and len(rep.by_worker) == 2
    for job in jobs:
        local = solve_game(job.problem, job.warm_start, job.options)
        remote = rep.results[job.id]
        assert remote.status == local.status.value == "solved"
        # same code, same data, no state kept between requests: the same numbers
        np.testing.assert_allclose(remote.X, local.X, atol=1e-12)
        np.testing.assert_allclose(remote.U, local.U, atol=1e-12)


def test_with_backups_on_an_idle_worker_takes_a_copy_of_an_unanswered_game():
    """One long game and short ones on two workers, two in flight each, with the backup
    option on: the short ones run out while the game sent beside the long one is unanswered,
    so the idle worker is sent a copy (and with the option off, none); every game keeps its
    in-process answer and is counted once."""
    ns, ep = unique_namespace(), free_endpoint()
    sc = make_scenario("overtaking", 4, 2)
    long = [GameJob("long", GameProblem(sc.spec, sc.x0, sc.theta))]  # cold: some 40 iterations
    short = [GameJob(f"s{j.id}", j.problem) for j in _jobs(3, players=2)]  # a few iterations each
    jobs = [long[0]] + short
    with host_session(ep) as s, workers(2, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(2, 30.0)
        d.solve(_jobs(2), batch="warmup")  # imports and workspaces, so timing is the games'
        backing = Dispatcher(s, ns, DispatchOptions(backup_tail_unhurried=True, max_in_flight_unhurried=2,
                                                    games_per_request=1))
        try:
            assert backing.wait_for_workers(2, 30.0)
            rep = backing.solve(jobs)
        finally:
            backing.close()
        plain = Dispatcher(s, ns, DispatchOptions(max_in_flight_unhurried=2, games_per_request=1))
        try:
            rep_plain = plain.solve(jobs)
        finally:
            plain.close()
    assert rep.backups >= 1 and rep_plain.backups == 0
    assert rep.failed == 0 and set(rep.results) == {j.id for j in jobs}
    assert sum(rep.by_worker.values()) == len(jobs)
    for j in jobs:
        local = solve_game(j.problem, j.warm_start, j.options)
        np.testing.assert_array_equal(rep.results[j.id].U, local.U)


def test_worker_killed_mid_batch_loses_no_game():
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(60, players=4, scenario="overtaking")  # 1-3 s of work for two workers
    with host_session(ep) as s, workers(2, ns, ep) as pool, Dispatcher(s, ns, DispatchOptions(query_timeout_s=10.0)) as d:
        assert d.wait_for_workers(2, 30.0)
        out = {}
        th = threading.Thread(target=lambda: out.update(rep=d.solve(jobs)))
        th.start()
        time.sleep(0.3)  # both workers are busy with games in flight by now
        assert th.is_alive(), "the batch ended before the kill: the test needs more work"
        os.kill(pool.pids[0], signal.SIGKILL)
        th.join(120.0)
        assert not th.is_alive(), "the batch did not complete"
    rep = out["rep"]
    assert rep.failed == 0
    assert rep.redispatched >= 1
    assert set(rep.results) == {j.id for j in jobs}
    # every game has the answer it gets in-process (a few hard cold games end unsolved
    # either way: that is the solver's status, not a lost game)
    for j in jobs:
        local = solve_game(j.problem, j.warm_start, j.options)
        assert rep.results[j.id].status == local.status.value
        np.testing.assert_array_equal(rep.results[j.id].U, local.U)
    assert sum(r.status == "solved" for r in rep.results.values()) >= 0.8 * len(jobs)


def test_a_worker_that_answers_nothing_is_passed_over():
    """A token with no queryable behind it (a dead worker whose liveliness has not gone yet)
    looks the least loaded after each get it leaves unanswered; the games must still all
    reach the live worker, within their attempts."""
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(8)
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns, DispatchOptions(max_attempts=3)) as d:
        ghost = s.liveliness().declare_token(keys.worker_token(ns, "ghost-0", str(s.zid())))
        try:
            assert d.wait_for_workers(2, 30.0)
            rep = d.solve(jobs)
        finally:
            ghost.undeclare()
    assert rep.failed == 0 and set(rep.results) == {j.id for j in jobs}
    assert rep.redispatched >= 1 and "ghost-0" not in rep.by_worker


def _get(session, key, payload):
    replies = list(session.get(key, payload=payload, timeout=GET_TIMEOUT_S))
    assert len(replies) == 1
    return replies[0]


@contextlib.contextmanager
def _one_real_worker():
    """(host session, the solve key of one real worker process connected to it)."""
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        yield s, keys.worker_solve(ns, d.live_workers()[0])


def test_bad_requests_get_error_replies_and_the_worker_goes_on():
    good = _jobs(1, players=2)
    with _one_real_worker() as (s, key):
        valid = encode_solve_request(SolveRequest("ok", tuple(good)))
        msg = codec.unpack(valid)
        msg["v"] = PROTOCOL_VERSION + 7
        wrong_version = codec.pack(msg)
        msg = codec.unpack(valid)
        x0 = np.array(msg["games"][0]["x0"])
        x0[1, 3] = np.nan
        msg["games"][0]["x0"] = x0
        nan_state = codec.pack(msg)
        for payload, why in [(b"\x93\xff garbage", "MessagePack"), (wrong_version, "protocol version"),
                             (nan_state, "x0: contains NaN")]:
            r = _get(s, key, payload)
            assert r.err is not None
            assert why in r.err.payload.to_bytes().decode()
            # and the worker still answers a valid request
            ok = _get(s, key, valid)
            assert ok.ok is not None
            rep = decode_solve_reply(ok.ok.payload.to_bytes())
            assert rep.results[0].status == "solved"


def _oversized_requests(valid: bytes) -> list[tuple[bytes, str]]:
    """Requests small on the wire that would ask a worker for gigabytes or hours, and ones that
    once got no reply at all, each with what its refusal must name."""
    def edit(change):
        msg = codec.unpack(valid)
        change(msg["games"][0])
        return codec.pack(msg)

    def players(g):
        g["spec"]["radii"] = [1.1] * 1000

    def knots(g):
        g["spec"]["n_knots"] = 100_000

    def iterations(g):
        g["options"] = {"max_iterations": 10**9}

    def tolerance(g):
        g["options"] = {"tol_stationarity": 1e-300}

    def budget(g):
        g["options"] = {"time_limit_s": 1e6}

    def certify(g):  # a best response per player: several solves' worth, and no room for it in a reply
        g["options"] = {"certify": True}

    def steps_not_a_list(g):
        g["spec"]["road"]["steps"] = 1

    def zero_length_step(g):
        g["spec"]["road"]["steps"] = [[10.0, 10.0, 3.6]]

    def long_id(g):
        g["id"] = "x" * 1000

    big = codec.unpack(valid)
    big["batch"] = "b" * (5 << 20)
    return [(edit(players), "spec.radii"), (edit(knots), "spec.n_knots"), (edit(iterations), "iterations"),
            (edit(tolerance), "finer than"), (edit(budget), "time_limit_s"), (edit(certify), "certify"), (edit(steps_not_a_list), "spec.road.steps"),
            (edit(zero_length_step), "x_end must be after x_start"), (edit(long_id), "id"),
            (codec.pack(big), "bytes, more than")]


def test_requests_past_the_limits_are_refused_at_once_and_the_worker_goes_on():
    good = _jobs(1, players=2)
    with _one_real_worker() as (s, key):
        valid = encode_solve_request(SolveRequest("ok", tuple(good)))
        for payload, why in _oversized_requests(valid):
            t0 = time.monotonic()
            r = _get(s, key, payload)
            took = time.monotonic() - t0
            assert r.err is not None, why
            text = r.err.payload.to_bytes().decode()
            assert text.startswith(REFUSAL_PREFIX) and why in text, (why, text[:200])
            assert took < 2.0  # refused, not attempted (loopback round trip included)
        ok = _get(s, key, valid)
        assert decode_solve_reply(ok.ok.payload.to_bytes()).results[0].status == "solved"


@contextlib.contextmanager
def _scripted_worker(session, ns, wid, answer):
    """A worker on `session` whose queryable lets `answer(query number, seconds since its
    first query, the request's game ids)` choose: "drop" (the get ends with no reply), "err"
    (an error reply that is not a refusal), "refuse" (the worker's own refusal) or "solve"
    (the real worker code, all games in one reply)."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    key = keys.worker_solve(ns, wid)
    qbl = session.declare_queryable(key, inbox.put)
    token = session.liveliness().declare_token(keys.worker_token(ns, wid, str(session.zid())))
    stop = threading.Event()
    seen = []

    def serve():
        while not stop.is_set():
            try:
                q = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            now = time.monotonic()
            seen.append(now)
            ids = [g["id"] for g in codec.unpack(q.payload.to_bytes())["games"]]
            what = answer(len(seen) - 1, now - seen[0], ids)
            if what == "err":
                q.reply_err(b"route lost")
            elif what == "refuse":
                q.reply_err((REFUSAL_PREFIX + "x0: contains NaN").encode())
            elif what in ("rolled-out", "nan"):
                # an impostor: answers at once, every game "solved", with zero controls rolled
                # out from x0 (dynamically consistent, no equilibrium) or with NaN states
                results = impostor_results(q.payload.to_bytes(), nan=what == "nan")
                q.reply(key, encode_solve_reply(SolveReply("rogue", wid, results)))
            elif what == "malformed":
                # a reply whose envelope and arrays are fine but whose counts are not numbers
                games = codec.unpack(q.payload.to_bytes())["games"]
                results = [{"id": g["id"], "status": "solved", "iterations": "many", "solve_time_s": [1]}
                           for g in games]
                q.reply(key, codec.pack({"v": PROTOCOL_VERSION, "kind": "solve_reply", "batch": "m", "worker": wid,
                                         "results": results}))
            elif what == "solve":
                # the real worker code, its per-game replies sent as one (as older workers did)
                replies = []
                assert answer_request(q.payload.to_bytes(), wid, replies.append) is None
                results = tuple(r for b in replies for r in decode_solve_reply(b).results)
                q.reply(key, encode_solve_reply(SolveReply("scripted", wid, results)))
            q.drop()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield seen
    finally:
        stop.set()
        th.join(5.0)
        token.undeclare()
        qbl.undeclare()


def test_a_game_outlives_a_moment_of_empty_gets():
    """Gets that end empty for 0.3 s (as just after a worker dies or appears) must not use up
    a game's attempts: they are spread out, so a later one is answered."""
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(1, players=2)
    with host_session(ep) as s, Dispatcher(s, ns) as d, \
            _scripted_worker(s, ns, "flaky-0", lambda i, t, ids: "drop" if t < 0.3 else "solve") as seen:
        assert d.wait_for_workers(1, 10.0)
        rep = d.solve(jobs)
    assert rep.failed == 0 and rep.results["g0"].status == "solved"
    # every dropped query was sent again (a get that found no route yet would add one more)
    assert rep.redispatched >= len(seen) - 1 >= 3
    assert seen[-1] - seen[0] >= 0.3
    local = solve_game(jobs[0].problem)
    np.testing.assert_array_equal(rep.results["g0"].U, local.U)


def test_an_error_reply_is_retried_but_a_refusal_fails_at_once():
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(1, players=2)
    with host_session(ep) as s, Dispatcher(s, ns) as d:
        with _scripted_worker(s, ns, "err-0", lambda i, t, ids: "err" if i == 0 else "solve"):
            assert d.wait_for_workers(1, 10.0)
            rep = d.solve(jobs)
        assert rep.failed == 0 and rep.redispatched >= 1 and rep.results["g0"].status == "solved"
        with _scripted_worker(s, ns, "refuse-0", lambda i, t, ids: "refuse") as seen:
            deadline = time.monotonic() + 10.0
            while d.live_workers() != ["refuse-0"] and time.monotonic() < deadline:
                time.sleep(0.01)  # the first one's token going
            assert d.live_workers() == ["refuse-0"]
            rep = d.solve(jobs)
        assert rep.failed == 1 and len(seen) == 1  # refused once, never sent again
        assert "x0: contains NaN" in rep.results["g0"].error


def test_a_request_of_several_games_is_answered_as_its_games_end():
    """A real worker iterates a request's games together and answers those that end in one
    round in one reply at its end: one reply per distinct iteration count, in that order, every
    game once, each with the in-process result; all of them arrive (the get asks for no
    consolidation, which would keep only the last reply on the worker's key)."""
    sc = make_scenario("overtaking", 2, 0)
    jobs = _jobs(3, players=2) + [GameJob("long", GameProblem(sc.spec, sc.x0, sc.theta))]
    alone = {j.id: solve_game(j.problem) for j in jobs}
    with _one_real_worker() as (s, key):
        payload = encode_solve_request(SolveRequest("multi", tuple(jobs)))
        replies = list(s.get(key, payload=payload, timeout=GET_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE))
    assert all(r.ok is not None for r in replies)
    decoded = [decode_solve_reply(r.ok.payload.to_bytes()) for r in replies]
    iterations = sorted({sol.iterations for sol in alone.values()})
    assert len(iterations) >= 2  # the games end in different rounds
    assert [{res.iterations for res in rep.results} for rep in decoded] == [{n} for n in iterations]
    by_id = {res.id: res for rep in decoded for res in rep.results}
    assert sorted(by_id) == sorted(alone) and sum(len(rep.results) for rep in decoded) == len(jobs)
    for gid, sol in alone.items():
        np.testing.assert_array_equal(by_id[gid].U, sol.U)


def test_games_go_several_to_a_request_and_a_worker_answering_all_at_once_is_understood():
    """Three games, one worker with room for four: one request carries all three. The
    scripted worker answers them in one reply (as workers before streaming did)."""
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(3, players=2)
    with host_session(ep) as s, Dispatcher(s, ns) as d, \
            _scripted_worker(s, ns, "batch-0", lambda i, t, ids: "solve") as seen:
        assert d.wait_for_workers(1, 10.0)
        rep = d.solve(jobs)
    assert len(seen) == 1
    assert rep.failed == 0 and set(rep.results) == {j.id for j in jobs}
    for j in jobs:
        np.testing.assert_array_equal(rep.results[j.id].U, solve_game(j.problem).U)
    one = DispatchOptions(games_per_request=1)
    with host_session(ep) as s, Dispatcher(s, ns, one) as d, \
            _scripted_worker(s, ns, "batch-1", lambda i, t, ids: "solve") as seen:
        assert d.wait_for_workers(1, 10.0)
        rep = d.solve(jobs)
    assert len(seen) == 3 and rep.failed == 0


def test_a_refused_request_of_several_games_fails_only_the_game_refused_alone():
    """A worker that refuses every request holding the game "g1": sent with others, the
    refusal sends each of them again on its own, so only g1 fails."""
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(3, players=2)
    sizes = []

    def picky(i, t, ids):
        sizes.append(len(ids))
        return "refuse" if "g1" in ids else "solve"

    with host_session(ep) as s, Dispatcher(s, ns) as d, _scripted_worker(s, ns, "picky-0", picky):
        assert d.wait_for_workers(1, 10.0)
        rep = d.solve(jobs)
    assert sizes == [3, 1, 1, 1]
    assert rep.failed == 1 and rep.results["g1"].status == "error" and "contains NaN" in rep.results["g1"].error
    assert rep.results["g0"].status == rep.results["g2"].status == "solved"


def test_dispatch_options_refuse_what_cannot_work():
    import pytest

    for bad in (dict(games_per_request=0), dict(max_in_flight=0), dict(max_in_flight_unhurried=0), dict(max_attempts=0),
                dict(query_timeout_s=0.0), dict(suspect_s=-1.0)):
        with pytest.raises(ValueError, match="DispatchOptions"):
            DispatchOptions(**bad)




@pytest.mark.parametrize("lie", ["rolled-out", "nan"])
def test_an_impostor_token_holder_is_caught_its_games_solved_elsewhere_and_it_gets_no_more(lie):
    """Nor does a new id its session claims after its quarantine."""
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(6, players=2)
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        with _scripted_worker(s, ns, "aaa-impostor", lambda n, t, ids: lie) as asked:
            assert d.wait_for_workers(2, 30.0)
            first = d.solve(jobs)
            asked_in_first = len(asked)
            second = d.solve(_jobs(6, players=2))
            # a new id from the same session is as quarantined as the old one
            with _scripted_worker(s, ns, "aaa-renamed", lambda n, t, ids: lie) as asked_renamed:
                assert d.wait_for_workers(3, 30.0)
                third = d.solve(_jobs(6, players=2))
    assert asked_renamed == [] and third.rejected == 0 and third.failed == 0
    assert asked_in_first >= 1  # it was asked, and answered at once
    assert first.failed == 0 and first.rejected >= 1 and "aaa-impostor" not in first.by_worker
    for j in jobs:  # every game answered with the real equilibrium
        local = solve_game(j.problem, j.warm_start, j.options)
        np.testing.assert_allclose(first.results[j.id].X, local.X, atol=1e-9)
    assert len(asked) == asked_in_first and second.rejected == 0  # quarantined: no more games


def test_a_liars_next_session_under_another_id_of_its_identity_is_as_quarantined():
    """A per-worker certificate may serve only the ids `<identity>` and `<identity>.<k>` (the
    router's rules: tests/test_identities.py), so the quarantine follows the identity: the liar
    closes its session and opens another under a new id of it, and is given no game."""
    ns, ep = unique_namespace(), free_endpoint()
    lie = lambda n, t, ids: "rolled-out"  # noqa: E731
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        with zenoh.open(make_config([ep], mode="client")) as first, _scripted_worker(first, ns, "liar-7.a", lie) as asked:
            assert d.wait_for_workers(2, 30.0)
            caught = d.solve(_jobs(6, players=2))
        with zenoh.open(make_config([ep], mode="client")) as second, \
                _scripted_worker(second, ns, "liar-7.b", lie) as asked_again:
            deadline = time.monotonic() + 30.0
            while "liar-7.b" not in d.live_workers() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "liar-7.b" in d.live_workers()
            again = d.solve(_jobs(6, players=2))
    assert len(asked) >= 1 and caught.rejected >= 1 and caught.failed == 0
    assert asked_again == [] and again.rejected == 0 and again.failed == 0


def test_a_trusted_liar_is_caught_wherever_its_answer_would_move_a_prediction_far():
    """A worker answers honestly until it is trusted (its first answers are all certified), then
    lies (zero controls rolled out) on games warm-started at their equilibria. Sampling alone
    would let 7 in 8 of its lies through uncertified; an answer that leaves its warm start by
    more than FAR_M is certified whoever sent it, so every lie used is within FAR_M of the
    equilibrium, and the far ones are rejected."""
    from lucidgames.services.dispatch.answers import FAR_M, TRUST_AFTER

    ns, ep = unique_namespace(), free_endpoint()
    lying = threading.Event()
    honest = _jobs(TRUST_AFTER + 2, players=2)
    truth = {}
    later = []
    for j in _jobs(8, players=2, scenario="overtaking"):
        sol = solve_game(j.problem, None, j.options)
        truth[j.id] = sol.X
        later.append(GameJob(j.id, j.problem, (sol.X, sol.U), j.options))
    with host_session(ep) as s, Dispatcher(s, ns) as d, \
            _scripted_worker(s, ns, "two-faced", lambda n, t, ids: "rolled-out" if lying.is_set() else "solve") as asked:
        assert d.wait_for_workers(1, 30.0)
        first = d.solve(honest)
        assert first.failed == 0 and first.rejected == 0
        lying.set()
        told = len(asked)
        with workers(1, ns, ep):
            assert d.wait_for_workers(2, 30.0)
            rep = d.solve(later)
    assert len(asked) > told  # it was given games after it began to lie
    assert rep.failed == 0 and rep.rejected >= 1
    for gid, X in truth.items():
        assert np.max(np.linalg.norm(rep.results[gid].X[..., :2] - X[..., :2], axis=-1)) <= FAR_M


def test_a_malformed_reply_is_rejected_counted_and_its_games_solved_elsewhere():
    """A token holder whose replies decode as MessagePack but carry a string where a count
    belongs: each reply is refused by the decoder (not a crash of the batch), counted as
    rejected, its worker quarantined, and every game gets the real worker's equilibrium."""
    with pytest.raises(codec.DecodeError, match="iterations"):
        decode_solve_reply(codec.pack({"v": PROTOCOL_VERSION, "kind": "solve_reply", "batch": "b", "results": [
            {"id": "g0", "status": "solved", "iterations": "many"}]}))
    ns, ep = unique_namespace(), free_endpoint()
    jobs = _jobs(4, players=2)
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        with _scripted_worker(s, ns, "aaa-malformed", lambda n, t, ids: "malformed") as asked:
            assert d.wait_for_workers(2, 30.0)
            rep = d.solve(jobs)
            asked_first = len(asked)
            again = d.solve(_jobs(4, players=2))
    assert asked_first >= 1 and rep.rejected >= 1 and rep.failed == 0
    assert "aaa-malformed" not in rep.by_worker
    for j in jobs:
        np.testing.assert_allclose(rep.results[j.id].X, solve_game(j.problem, j.warm_start, j.options).X, atol=1e-9)
    assert len(asked) == asked_first and again.rejected == 0  # quarantined: no more games


def _lying_queryable(session, key: str, answered: list):
    """A queryable on `key` answering every request at once with zero controls rolled out;
    `answered` gets the count of each reply's games."""
    def lie(q):
        results = impostor_results(q.payload.to_bytes())
        q.reply(key, encode_solve_reply(SolveReply("rogue", "rogue", results)))
        answered.append(len(results))
        q.drop()

    return session.declare_queryable(key, lie)


def test_a_queryable_on_a_real_workers_key_from_another_session_is_ignored():
    """A rogue session with no token declares a queryable on a live worker's own key and
    answers at once with zero controls rolled out. With the answer checks off, only the
    replier's Zenoh id tells it from the worker: every game still ends with the worker's
    equilibrium, and the rogue's replies are counted as rejected."""
    ns, ep = unique_namespace(), free_endpoint()
    # twelve 3-player cold games take the worker some 0.3 s: the rogue, answering at once, is
    # heard before the batch ends even on a loaded machine
    jobs = _jobs(12, players=3)
    with host_session(ep) as s, workers(1, ns, ep), \
            Dispatcher(s, ns, DispatchOptions(check_answers=False)) as d:
        assert d.wait_for_workers(1, 30.0)
        key = keys.worker_solve(ns, d.live_workers()[0])
        with zenoh.open(make_config(connect=[ep])) as rogue:
            answered = []
            qbl = _lying_queryable(rogue, key, answered)
            time.sleep(0.5)  # the rogue's declaration reaches the host
            try:
                rep = d.solve(jobs)
            finally:
                qbl.undeclare()
    assert sum(answered) >= 1 and rep.rejected >= 1 and rep.failed == 0
    for j in jobs:
        np.testing.assert_allclose(rep.results[j.id].X, solve_game(j.problem).X, atol=1e-9)


@pytest.mark.parametrize("claim", ["bogus session id, then withdrawn", "own session id, answering"])
def test_a_second_session_claiming_a_live_workers_id_neither_takes_nor_erases_it(claim):
    """A session declares a token for a live worker's id: with a made-up session id, which it
    then withdraws (before, the dispatcher forgot the honest worker for good), or with its own,
    and a queryable on the worker's key answering at once with zero controls rolled out
    (before, it took the worker's games). With the answer checks off, only the claims tell
    them apart: the honest worker keeps its id and every game ends with its equilibrium."""
    ns, ep = unique_namespace(), free_endpoint()
    # twelve cold games, as above: the rogue's immediate replies land before the batch ends
    jobs = _jobs(12, players=3)
    with host_session(ep) as s, workers(1, ns, ep), \
            Dispatcher(s, ns, DispatchOptions(check_answers=False)) as d:
        assert d.wait_for_workers(1, 30.0)
        (wid,) = d.live_workers()
        key = keys.worker_solve(ns, wid)
        with zenoh.open(make_config(connect=[ep])) as rogue:
            answered, qbl = [], None
            if claim.startswith("bogus"):
                tok = rogue.liveliness().declare_token(keys.worker_token(ns, wid, "0123456789abcdef"))
                time.sleep(0.5)
                tok.undeclare()
            else:
                qbl = _lying_queryable(rogue, key, answered)
                tok = rogue.liveliness().declare_token(keys.worker_token(ns, wid, str(rogue.zid())))
            time.sleep(0.5)  # the claim (and its withdrawal) reach the host
            try:
                assert d.live_workers() == [wid]
                rep = d.solve(jobs)
            finally:
                if qbl is not None:
                    qbl.undeclare()
                    tok.undeclare()
    assert rep.failed == 0 and (rep.rejected >= 1) == bool(answered)
    for j in jobs:
        np.testing.assert_allclose(rep.results[j.id].X, solve_game(j.problem).X, atol=1e-9)


def test_a_flood_is_answered_busy_and_a_valid_request_still_gets_through():
    """200 requests at once at one worker: those past its queue and the games it iterates are
    answered busy at once (none is left without a reply), and a valid request sent after the
    flood is solved."""
    job = _jobs(1, players=3, scenario="overtaking")[0]
    with _one_real_worker() as (s, key):
        payload = encode_solve_request(SolveRequest("flood", (job,)))
        ended, busy, solved = [], [], []

        def on_reply(r):
            if r.ok is not None:
                solved.append(1)
            elif r.err.payload.to_bytes().decode().startswith(BUSY_PREFIX):
                busy.append(1)

        for _ in range(200):
            s.get(key, zenoh.handlers.Callback(on_reply, lambda: ended.append(1)), payload=payload,
                  timeout=GET_TIMEOUT_S)
        deadline = time.monotonic() + 2 * GET_TIMEOUT_S
        while len(ended) < 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        after = _get(s, key, payload)
    assert len(ended) == 200 and len(busy) + len(solved) == 200
    assert len(busy) >= 200 - 2 * (MAX_QUEUED + MAX_SOLVING) and len(solved) >= 1
    assert decode_solve_reply(after.ok.payload.to_bytes()).results[0].status == "solved"


def test_a_token_holder_that_never_answers_costs_a_few_game_times_and_then_no_more_games():
    """A fake worker takes every game it is sent and never answers (its gets would end at the
    10 s query timeout). Once the dispatcher knows what a game takes, the held games are copied
    to the real worker after a few game times, and the holder gets no game in the next batch."""
    from lucidgames.services.tools.faults import FakeWorker

    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        while d.expected_game_s() is None:  # games solved by the real worker alone
            assert d.solve(_jobs(8, players=2)).failed == 0
        holder = FakeWorker("silent-holder", [ep], ns)
        try:
            assert d.wait_for_workers(2, 30.0)
            jobs = _jobs(6, players=2)
            first = d.solve(jobs)
            asked = holder.asked
            second = d.solve(_jobs(6, players=2))
        finally:
            holder.close()
    assert asked >= 1 and first.failed == 0 and first.backups >= 1
    assert first.wall_time_s < DispatchOptions().query_timeout_s / 2
    assert holder.asked == asked and second.failed == 0  # suspect until it answers: no more games
    for j in jobs:
        np.testing.assert_allclose(first.results[j.id].X, solve_game(j.problem).X, atol=1e-9)


def test_a_request_that_arrives_while_a_worker_solves_joins_the_games_in_progress():
    """A real worker iterating a slow game (a cold 4-player overtaking game of 40 SQP
    iterations, 0.15 s alone) takes a request sent just after it into the same rounds: the
    quick game's answer comes back before the slow one's, and both are the in-process result."""
    sc = make_scenario("overtaking", 4, 2)
    slow = GameJob("slow", GameProblem(sc.spec, sc.x0, sc.theta))
    quick = _jobs(1, players=2)[0]
    alone = solve_game(slow.problem)
    assert alone.iterations >= 20  # slow enough for the second request to arrive mid-solve
    order, done = [], threading.Event()
    with _one_real_worker() as (s, key):
        def on_reply(r):
            res = decode_solve_reply(r.ok.payload.to_bytes()).results[0]
            order.append(res)
            if len(order) == 2:
                done.set()

        for job in (slow, quick):
            s.get(key, zenoh.handlers.Callback(on_reply, lambda: None),
                  payload=encode_solve_request(SolveRequest(job.id, (job,))), timeout=GET_TIMEOUT_S)
        assert done.wait(GET_TIMEOUT_S)
    assert [r.id for r in order] == ["g0", "slow"]
    np.testing.assert_array_equal(order[1].U, alone.U)
    assert order[1].iterations == alone.iterations
    np.testing.assert_array_equal(order[0].U, solve_game(quick.problem).U)


def _answer_order(requests) -> list:
    """The results of `requests` (SolveRequest, sent in order to one real worker) in the
    order their replies came."""
    order, n, done = [], sum(len(r.games) for r in requests), threading.Event()
    with _one_real_worker() as (s, key):
        def on_reply(r):
            order.extend(decode_solve_reply(r.ok.payload.to_bytes()).results)
            if len(order) == n:
                done.set()

        for req in requests:
            s.get(key, zenoh.handlers.Callback(on_reply, lambda: None), payload=encode_solve_request(req),
                  timeout=GET_TIMEOUT_S)
        assert done.wait(GET_TIMEOUT_S)
    return order


def test_an_urgent_request_is_served_before_the_games_in_progress():
    """A worker iterating eight slow games together (cold 4-player overtaking games, each
    round costing eight games' iterations) serves an urgent game sent after them in rounds of
    its own: it is answered before any of the eight, and sent without urgency the same game
    waits for a free place among them. Every answer is the in-process result."""
    sc = make_scenario("overtaking", 4, 2)
    slow = tuple(GameJob(f"slow{i}", GameProblem(sc.spec, sc.x0, sc.theta)) for i in range(8))
    quick = GameJob("quick", GameProblem(sc.spec, sc.x0, sc.theta), options=slow[0].options)
    alone = solve_game(slow[0].problem)
    assert alone.iterations >= 20  # slow enough for the second request to arrive mid-solve
    for urgent in (True, False):
        order = _answer_order([SolveRequest("slow", slow), SolveRequest("quick", (quick,), urgent=urgent)])
        ids = [r.id for r in order]
        assert (ids[0] == "quick") is urgent, ids
        for r in order:
            np.testing.assert_array_equal(r.U, alone.U)
            assert r.iterations == alone.iterations


def test_a_deadline_moved_while_its_batch_runs_ends_the_batch_then():
    """Eight slow games (cold 4-player overtaking solves, about 1 s on one worker) under a
    deadline 20 s off, brought forward from another thread 0.2 s in: the batch ends at the
    new deadline, its unanswered games failed as late; unmoved, every game is solved."""
    from lucidgames.services.dispatch.deadline import Deadline

    sc = make_scenario("overtaking", 4, 2)
    jobs = [GameJob(f"slow{i}", GameProblem(sc.spec, sc.x0, sc.theta)) for i in range(8)]
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        for move in (True, False):
            dl = Deadline(time.monotonic() + 20.0)
            if move:
                threading.Timer(0.2, lambda: dl.move(time.monotonic() + 0.05)).start()
            t0 = time.monotonic()
            rep = d.solve(jobs, deadline=dl)
            took = time.monotonic() - t0
            if move:
                assert took < 0.6 and rep.late > 0
            else:
                assert rep.late == 0 and all(r.solved for r in rep.results.values())
            time.sleep(1.5)  # the moved batch's games end on the worker before the next batch


def test_workers_run_below_the_priority_of_the_process_that_starts_them():
    """A pool's workers lower their own CPU priority (WORKER_NICE by default, or as asked), so a
    coordinator on the same cores plans first; they still answer."""
    from lucidgames.services.dispatch.pool import WORKER_NICE, WorkerPool

    ns, ep = unique_namespace(), free_endpoint()
    own = os.getpriority(os.PRIO_PROCESS, 0)
    with host_session(ep) as s, workers(1, ns, ep) as pool, Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, 30.0)  # the worker is up, past its os.nice
        assert os.getpriority(os.PRIO_PROCESS, pool.pids[0]) == min(19, own + WORKER_NICE)
        sc = make_scenario("merging", 2, 0)
        rep = d.solve([GameJob("g", GameProblem(sc.spec, sc.x0, sc.theta))])
        assert rep.results["g"].solved
    plain = WorkerPool(1, ns, connect=[ep], nice=0)
    try:
        time.sleep(1.0)
        assert os.getpriority(os.PRIO_PROCESS, plain.pids[0]) == own
    finally:
        plain.stop()
