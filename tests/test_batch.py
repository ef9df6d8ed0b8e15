"""The dispatch batch's transitions, fed made-up events (no network: the Zenoh path is tested in
test_worker_pool)."""

import numpy as np
import pytest

from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.messages import GameJob, GameResult
from lucidgames.services.dispatch.batch import Batch
from lucidgames.services.dispatch.report import DispatchOptions
from lucidgames.services.scene.scenarios import make_scenario


def _jobs(n):
    sc = make_scenario("merging", 2, 0)
    return [GameJob(f"g{i}", GameProblem(sc.spec, sc.x0, sc.theta)) for i in range(n)]


def _answer(gid):
    return GameResult(gid, "solved", np.zeros((2, 21, 4)), np.zeros((2, 20, 2)), solve_time_s=0.001)


def _ids(send):
    return [j.id for j in send.jobs]


def test_games_are_shared_out_over_the_workers_a_request_each():
    b = Batch(_jobs(6), DispatchOptions(), "b", now=0.0)
    sends = b.poll(["w1", "w2"], 0.0, 0.0)
    sent = [g for s in sends for g in _ids(s)]
    assert sorted(sent) == [f"g{i}" for i in range(6)]  # each game once
    assert sends[0].worker == "w1" and _ids(sends[0]) == ["g0", "g1", "g2"]  # half of them, to the first
    per_worker = {w: sum(len(s.jobs) for s in sends if s.worker == w) for w in ("w1", "w2")}
    assert per_worker == {"w1": 3, "w2": 3}
    assert b.poll(["w1", "w2"], 0.0, 0.0) == []  # nothing left to send, and no worker is idle
    for s in sends:
        b.on_results(s.token, [_answer(g) for g in _ids(s)], 0.002)
        b.on_done(s.token, 0.0)
    rep = b.report(0.01)
    assert b.done and rep.failed == 0 and rep.redispatched == 0 and rep.by_worker == {"w1": 3, "w2": 3}


def test_a_request_that_ends_unanswered_goes_again_after_a_pause_and_its_worker_is_suspect():
    opt = DispatchOptions(retry_pause_s=0.1, suspect_s=1.0)
    b = Batch(_jobs(1), opt, "b", now=0.0)
    (s,) = b.poll(["w1", "w2"], 0.0, 0.0)
    assert s.worker == "w1"
    b.on_error(s.token, "timeout")
    b.on_done(s.token, 0.0)
    assert b.poll(["w1", "w2"], 0.05, 0.05) == []  # still pausing
    (again,) = b.poll(["w1", "w2"], 0.1, 0.1)
    assert again.worker == "w2" and _ids(again) == ["g0"]  # w1 is suspect
    b.on_results(again.token, [_answer("g0")], 0.2)
    assert b.done and b.report(0.2).redispatched == 1


def test_a_game_fails_after_the_last_attempt_naming_the_last_error():
    b = Batch(_jobs(1), DispatchOptions(max_attempts=2, retry_pause_s=0.0), "b", now=0.0)
    for k in range(2):
        (s,) = b.poll(["w1"], float(k), float(k))
        b.on_error(s.token, "lost route")
        b.on_done(s.token, float(k))
    assert b.done
    r = b.results["g0"]
    assert r.status == "error" and "2 attempts" in r.error and "lost route" in r.error


def test_a_refused_request_of_several_is_sent_again_game_by_game_and_only_the_bad_one_fails():
    b = Batch(_jobs(3), DispatchOptions(), "b", now=0.0)
    (s,) = b.poll(["w1"], 0.0, 0.0)
    assert _ids(s) == ["g0", "g1", "g2"]
    b.on_refused(s.token, "bad solve request: g1")
    b.on_done(s.token, 0.0)
    singles = b.poll(["w1"], 0.0, 0.0)
    assert [_ids(x) for x in singles] == [["g0"], ["g1"], ["g2"]]
    for x in singles:
        if _ids(x) == ["g1"]:
            b.on_refused(x.token, "bad solve request: g1")
        else:
            b.on_results(x.token, [_answer(_ids(x)[0])], 0.0)
        b.on_done(x.token, 0.0)
    assert b.done
    assert [b.results[g].status for g in ("g0", "g1", "g2")] == ["solved", "error", "solved"]
    assert b.report(0.0).redispatched == 0


def test_an_idle_worker_gets_a_copy_of_the_last_game_queued_on_a_busy_one_and_the_first_answer_counts():
    b = Batch(_jobs(3), DispatchOptions(games_per_request=4, backup_tail_unhurried=True), "b", now=0.0)
    (s,) = b.poll(["w1"], 0.0, 0.0)  # all three on the only worker
    (backup,) = b.poll(["w1", "w2"], 0.0, 0.0)
    assert backup.worker == "w2" and _ids(backup) == ["g2"]
    b.on_results(backup.token, [_answer("g2")], 0.001)
    b.on_results(s.token, [_answer("g0"), _answer("g1"), _answer("g2")], 0.003)
    b.on_done(s.token, 0.0)
    b.on_done(backup.token, 0.0)
    rep = b.report(0.0)
    assert b.done and rep.backups == 1 and rep.by_worker == {"w2": 1, "w1": 2}


def test_without_a_live_worker_for_the_timeout_the_unsent_games_fail():
    b = Batch(_jobs(2), DispatchOptions(no_worker_timeout_s=5.0), "b", now=0.0)
    assert b.poll([], 4.0, 4.0) == [] and not b.done
    b.poll([], 5.5, 5.5)
    assert b.done and all("no live worker" in r.error for r in b.results.values())


def test_duplicate_ids_are_a_caller_mistake():
    j = _jobs(1)[0]
    with pytest.raises(ValueError, match="duplicate"):
        Batch([j, j], DispatchOptions(), "b", now=0.0)


def test_at_the_deadline_what_has_not_come_fails_and_its_worker_is_suspect():
    from lucidgames.services.dispatch.report import MISSED_DEADLINE

    b = Batch(_jobs(4), DispatchOptions(games_per_request=2, suspect_s=1.0), "b", now=0.0, deadline=0.1)
    sends = b.poll(["w1", "w2"], 0.0, 0.0)
    assert b.wait_s(0.08) <= 0.02 + 1e-12  # the caller wakes at the deadline
    hung = [g for s in sends if s.worker == "w2" for g in _ids(s)]
    for s in sends:
        if s.worker == "w1":  # w1 answers; w2 hangs
            b.on_results(s.token, [_answer(g) for g in _ids(s)], 0.05)
    assert hung and b.poll(["w1", "w2"], 0.1, 0.1) == [] and b.done
    rep = b.report(0.1)
    assert rep.late == len(hung) and rep.failed == len(hung)
    assert all(b.results[g].error == MISSED_DEADLINE for g in hung)
    assert b.suspect_until["w2"] == 1.1 and "w1" not in b.suspect_until and "w2" in b.quarantined


def test_a_worker_silent_past_its_expected_game_times_is_overdue_and_its_games_are_copied():
    """Expected game time 10 ms, factor 6: w1 answers one game at 20 ms, then nothing; at 50 ms
    it is not overdue yet (30 ms since its answer), at 90 ms it is: its open games go to w2,
    which answers them, and w1 is suspect from then on."""
    opt = DispatchOptions(overdue_factor=6.0, overdue_floor_s=0.02, backup_tail=False)
    b = Batch(_jobs(6), opt, "b", now=0.0, expected_game_s=0.01)
    sends = b.poll(["w1", "w2"], 0.0, 0.0)
    s1 = next(s for s in sends if s.worker == "w1")
    b.on_results(s1.token, [_answer(_ids(s1)[0])], 0.02)
    for s2 in (s for s in sends if s.worker == "w2"):
        b.on_results(s2.token, [_answer(g) for g in _ids(s2)], 0.02)
        b.on_done(s2.token, 0.02)
    assert b.poll(["w1", "w2"], 0.05, 0.05) == [] and not b.overdue
    (copy,) = b.poll(["w1", "w2"], 0.09, 0.09)
    assert copy.worker == "w2" and _ids(copy) == _ids(s1)[1:]
    assert "w1" in b.overdue and b.suspect_until["w1"] > 0.09
    assert b.poll(["w1", "w2"], 0.2, 0.2) == []  # each game is copied once
    b.on_results(copy.token, [_answer(g) for g in _ids(copy)], 0.1)
    rep = b.report(0.1)
    assert b.done and rep.failed == 0 and rep.backups == len(_ids(copy)) and rep.by_worker["w2"] == 5


def test_without_an_expected_game_time_nothing_is_overdue():
    b = Batch(_jobs(2), DispatchOptions(backup_tail=False), "b", now=0.0)
    b.poll(["w1", "w2"], 0.0, 0.0)
    assert b.poll(["w1", "w2"], 5.0, 5.0) == [] and not b.overdue


def test_with_a_deadline_each_game_goes_with_a_budget_that_ends_there():
    from lucidgames.protocol.solution import SolverOptions

    b = Batch(_jobs(2), DispatchOptions(), "b", now=10.0, deadline=10.12)
    sends = b.poll(["w1"], 10.02, 10.02)
    budgets = [j.options.time_limit_s for s in sends for j in s.jobs]
    assert budgets and all(abs(t - 0.1) < 1e-9 for t in budgets)
    assert all(j.options.max_iterations == SolverOptions().max_iterations for s in sends for j in s.jobs)
    no_deadline = Batch(_jobs(1), DispatchOptions(), "b", now=0.0).poll(["w1"], 0.0, 0.0)
    assert no_deadline[0].jobs[0].options.time_limit_s == SolverOptions().time_limit_s
