"""Coordinator and closed loop over real Zenoh sessions and real worker processes."""

import contextlib
import os
import signal
import threading
import time

import msgpack
import pytest
import numpy as np
import zenoh

from lucidgames.protocol import codec, keys
from lucidgames.protocol.messages import Observation, decode_control, encode_observation
from lucidgames.services.coordinator.core import CoordinatorCore
from lucidgames.services.coordinator.service import CoordinatorService
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.sim.episode import EpisodeConfig, run_episode
from lucidgames.services.scene.scenarios import make_scenario
from tests.zenoh_helpers import free_endpoint, host_session, unique_namespace, workers

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes

TIMEOUT_S = 30.0


def _plain_client(endpoint: str) -> zenoh.Session:
    """A client that uses no project code: stock config, client mode, loopback only."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", f'["{endpoint}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


@contextlib.contextmanager
def _prior_service(sc):
    """A coordinator service (method prior) on its own loopback session, not yet serving:
    yields (session, namespace, service, errors, controls, start), start() runs it."""
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, Dispatcher(s, ns) as d:
        core = CoordinatorCore(sc.spec, sc.theta[0], "prior", d.solve)
        svc = CoordinatorService(s, ns, "demo", core)
        errors, controls = [], []
        sub_e = s.declare_subscriber(keys.coordinator_error(ns, "demo"), lambda smp: errors.append(codec.unpack(smp.payload.to_bytes())))
        sub_c = s.declare_subscriber(keys.control(ns, "demo"), lambda smp: controls.append(decode_control(smp.payload.to_bytes())))
        stop = threading.Event()
        th = threading.Thread(target=svc.serve, args=(stop,), daemon=True)
        try:
            yield s, ns, svc, errors, controls, th.start
        finally:
            stop.set()
            if th.is_alive():
                th.join(5.0)
            sub_e.undeclare(); sub_c.undeclare()
            svc.close()


def test_bad_observations_get_a_clear_error_and_the_coordinator_keeps_running():
    sc = make_scenario("overtaking", 2, 0)
    with _prior_service(sc) as (s, ns, svc, errors, controls, start):
        start()
        nan_x = sc.x0.copy()
        nan_x[1, 0] = np.nan
        bad = [
            b"\x00\x01 not msgpack",
            encode_observation(Observation("demo", 0, 0.0, np.zeros((3, 4)))),  # wrong player count
            encode_observation(Observation("demo", 0, 0.0, nan_x)),
            encode_observation(Observation("other-scene", 0, 0.0, sc.x0)),
        ]
        for payload in bad:
            s.put(keys.observation(ns, "demo"), payload)
        s.put(keys.observation(ns, "demo"), encode_observation(Observation("demo", 0, 0.0, sc.x0)))
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not (len(errors) >= 4 and controls):
            time.sleep(0.05)
    texts = [e["error"] for e in errors]
    assert len(texts) == 4, texts
    assert "MessagePack" in texts[0]
    assert "shape (3, 4), expected (2, 4)" in texts[1]
    assert "NaN" in texts[2]
    assert "other-scene" in texts[3]
    assert len(controls) == 1 and controls[0].step == 0 and np.all(np.isfinite(controls[0].u))


def test_an_oversized_observation_and_a_flood_are_bounded_and_the_newest_still_gets_its_control():
    """An observation past MAX_OBSERVATION_BYTES is refused unread, with an error naming the
    limit; a flood queues at most INBOX_MAX observations (the oldest dropped, counted), and the
    newest gets its step."""
    from lucidgames.protocol.messages import MAX_OBSERVATION_BYTES
    from lucidgames.services.coordinator.service import INBOX_MAX

    sc = make_scenario("overtaking", 2, 0)
    with _prior_service(sc) as (s, ns, svc, errors, controls, start):
        key = keys.observation(ns, "demo")
        s.put(key, b"{" + b" " * (2 * MAX_OBSERVATION_BYTES))
        n = 3 * INBOX_MAX
        for k in range(n):
            x = sc.x0.copy()
            x[:, 0] += 0.15 * k * x[:, 3]
            s.put(key, encode_observation(Observation("demo", k, 0.15 * k, x)))
        time.sleep(0.5)
        assert svc._inbox.qsize() <= INBOX_MAX
        start()
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not any(c.step == n - 1 for c in controls):
            time.sleep(0.05)
    # the oversized one was the oldest: dropped with the others, unread
    assert svc.dropped == n + 1 - INBOX_MAX
    assert sorted(c.step for c in controls) == list(range(n - INBOX_MAX, n))  # each one kept answered
    assert errors == []
    with _prior_service(sc) as (s, ns, svc, errors, controls, start):
        start()
        s.put(keys.observation(ns, "demo"), b"{" + b" " * (2 * MAX_OBSERVATION_BYTES))
        s.put(keys.observation(ns, "demo"), encode_observation(Observation("demo", 0, 0.0, sc.x0)))
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not (errors and controls):
            time.sleep(0.05)
    assert [e["error"] for e in errors] == [f"observation: {2 * MAX_OBSERVATION_BYTES + 1} bytes, more than the "
                                            f"{MAX_OBSERVATION_BYTES} an observation may have"]
    assert [c.step for c in controls] == [0]


def test_observations_that_queue_up_during_a_step_get_one_step_at_the_newest():
    """A source faster than the steps: what queued behind a step is not stepped one by one,
    later and later; the newest valid observation gets the next step, the others are counted
    as skipped and get a control at once (read off the newest checked plan, or, before there is
    one, the minimal-risk manoeuvre), and one that does not decode is still reported."""
    sc = make_scenario("overtaking", 2, 0)
    with _prior_service(sc) as (s, ns, svc, errors, controls, start):
        # all six arrive before the service takes any: as if a step had run that long
        # a sensor that sends again what it is not sure went: steps 2 and 4 come twice
        for k in (0, 1, 2, 2, 3, 4, 4):
            s.put(keys.observation(ns, "demo"), encode_observation(Observation("demo", k, k * 0.15, sc.x0)))
        s.put(keys.observation(ns, "demo"), b"\x00 not msgpack")
        deadline = time.monotonic() + TIMEOUT_S
        while svc._inbox.qsize() < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        start()
        while time.monotonic() < deadline and not (len(errors) >= 3 and len(controls) >= 5):
            time.sleep(0.02)
        # a step already taken, later, is refused too
        for k in (4, 5):
            s.put(keys.observation(ns, "demo"), encode_observation(Observation("demo", k, k * 0.15, sc.x0)))
        while time.monotonic() < deadline and len(controls) < 6:
            time.sleep(0.02)
        time.sleep(0.3)
    assert [c.step for c in controls] == [0, 1, 2, 3, 4, 5]
    assert all(c.u[1] < 0 for c in controls[:4])  # no plan yet: braking in the lane
    assert svc.skipped == 4
    msgs = sorted(e["error"] for e in errors)
    assert len(msgs) == 4 and "MessagePack" in msgs[0]
    assert msgs[1:] == ["observation: step 2 came more than once", "observation: step 4 came more than once",
                        "observation: step 4 is not after 4"], msgs


def _at_step(n: int, action):
    """A progress factory for run_episode that calls `action()` once, after step n."""

    class Bar:
        done = 0

        def update(self, k):
            self.done += k
            if self.done == n:
                action()

        def close(self):
            pass

    return lambda total: Bar()


def test_plain_zenoh_client_reads_the_belief_during_a_run():
    ns, ep = unique_namespace(), free_endpoint()
    got = {}

    def query():
        with _plain_client(ep) as c:
            r = list(c.get(f"{ns}/demo/belief", timeout=TIMEOUT_S))
            got["belief"] = msgpack.unpackb(r[0].ok.payload.to_bytes())
            r = list(c.get(f"{ns}/demo/belief?format=json", timeout=TIMEOUT_S))
            got["json"] = r[0].ok.payload.to_bytes().decode()

    query_during_run = _at_step(4, query)

    cfg = EpisodeConfig(scenario="merging", players=2, method="lucidgames", seed=2, duration_s=1.2, workers=2,
                        namespace=ns, listen=(ep,))
    epi = run_episode(cfg, progress_factory=query_during_run)
    b = got["belief"]
    assert b["schema"].startswith("lucidgames.belief/") and b["scene"] == "demo"
    assert b["param_names"] == ["agent1.speed", "agent1.lane", "agent1.aggressiveness"]
    assert len(b["mean"]) == 3 and len(b["cov"]) == 3 and all(len(r) == 3 for r in b["cov"])
    assert 0 <= b["step"] <= 4
    assert '"param_names"' in got["json"]
    assert epi.summary["failed"] == 0


def test_worker_killed_mid_episode_costs_no_step():
    ns, ep = unique_namespace(), free_endpoint()
    with workers(2, ns, ep) as pool:
        killed = {}

        def kill():
            os.kill(pool.pids[0], signal.SIGKILL)
            killed["at"] = 3

        kill_at_step_3 = _at_step(3, kill)

        cfg = EpisodeConfig(scenario="overtaking", players=2, method="lucidgames", seed=0, duration_s=1.5,
                            workers=0, namespace=ns, listen=(ep,))
        epi = run_episode(cfg, progress_factory=kill_at_step_3)
    assert killed
    s = epi.summary
    assert s["failed"] == 0 and s["missed_controls"] == 0
    assert s["steps"] == 10
    assert all(o.belief is not None and np.all(np.isfinite(o.belief.mean)) for o in epi.outputs)


def test_a_refused_step_ends_the_simulators_wait_at_once():
    """A coordinator whose step fails says so on its error key with the step; the simulator
    counts the control as missed and goes on instead of waiting out its control timeout."""
    from lucidgames.services.sim.simulator import SimulatorService, World

    ns, ep = unique_namespace(), free_endpoint()
    sc = make_scenario("overtaking", 2, 0)

    def broken(jobs):
        raise RuntimeError("the pool is on fire")

    with host_session(ep) as s:
        core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", broken)
        svc = CoordinatorService(s, ns, "demo", core)
        stop = threading.Event()
        th = threading.Thread(target=svc.serve, args=(stop,), daemon=True)
        th.start()
        # the first step plans locally (no batch yet); the later ones need the broken pool
        sim = SimulatorService(s, ns, "demo", World(sc, 0), control_timeout_s=TIMEOUT_S)
        try:
            time.sleep(0.1)
            t0 = time.monotonic()
            sim.run(3)
            waited = time.monotonic() - t0
        finally:
            stop.set()
            th.join(5.0)
            sim.close()
            svc.close()
    assert sim.missed_controls == 2 and svc.errors == 2
    assert waited < TIMEOUT_S  # not one control timeout was waited out


def test_a_scene_is_reset_by_an_observation_that_says_so_and_not_otherwise():
    """Replaying scene after scene into one coordinator: an observation with `reset` starts the
    scene anew (step and time counters, belief, plans); the same observation without it is refused."""
    sc = make_scenario("overtaking", 2, 0)
    with _prior_service(sc) as (s, ns, svc, errors, controls, start):
        start()
        deadline = time.monotonic() + TIMEOUT_S

        def send(obs, n_controls, n_errors):
            s.put(keys.observation(ns, "demo"), encode_observation(obs))
            while time.monotonic() < deadline and (len(controls) < n_controls or len(errors) < n_errors):
                time.sleep(0.02)

        send(Observation("demo", 0, 0.0, sc.x0), 1, 0)
        send(Observation("demo", 1, 0.15, sc.x0), 2, 0)
        first_core = svc.core
        send(Observation("demo", 0, 0.0, sc.x0), 2, 1)  # back in time, no reset: refused
        send(Observation("demo", 0, 0.0, sc.x0, reset=True), 3, 1)
    assert [c.step for c in controls] == [0, 1, 0]
    assert len(errors) == 1 and "is not after" in errors[0]["error"]
    assert svc.core is not first_core and svc.core.prev_step == 0 and svc.core.steps_planned == 1


def test_a_second_coordinator_on_a_scene_is_refused_and_the_scene_is_free_again_when_the_first_closes():
    sc = make_scenario("overtaking", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, _plain_client(ep) as other:
        first = CoordinatorService(s, ns, "demo", CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None))
        try:
            with pytest.raises(RuntimeError, match="has a coordinator already"):
                CoordinatorService(other, ns, "demo", CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None))
            elsewhere = CoordinatorService(other, ns, "another", CoordinatorCore(sc.spec, sc.theta[0], "prior",
                                                                                   lambda jobs: None))
            elsewhere.close()
        finally:
            first.close()
        time.sleep(0.3)  # the token's end reaches the other session
        again = CoordinatorService(other, ns, "demo", CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None))
        again.close()


def test_a_flood_of_belief_gets_is_answered_within_the_rate_bound_and_every_get_has_a_reply():
    """A viewer of its own asks for the belief 1000 times at once: at most the burst and the
    rate's share of the time are answered with the belief, the rest refused with a reply that
    says why; a get after a pause is answered again."""
    from lucidgames.services.coordinator.service import QUERY_BURST, QUERY_RATE_HZ

    sc = make_scenario("overtaking", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, _plain_client(ep) as c:
        svc = CoordinatorService(s, ns, "demo", CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None))
        time.sleep(0.3)  # the queryable reaches the client
        t0 = time.monotonic()
        answers = []
        handlers = [c.get(keys.belief(ns, "demo"), timeout=TIMEOUT_S) for _ in range(1000)]
        for h in handlers:
            answers.extend(h)
        took = time.monotonic() - t0
        time.sleep(1.0)
        after = list(c.get(keys.belief(ns, "demo"), timeout=TIMEOUT_S))
        svc.close()
    ok = [r for r in answers if r.ok is not None]
    busy = [r for r in answers if r.ok is None and r.err.payload.to_bytes().startswith(b"busy:")]
    assert len(ok) + len(busy) == 1000  # every get has its reply
    assert 1 <= len(ok) <= QUERY_BURST + QUERY_RATE_HZ * took + 1
    assert busy  # unless the flood took 20 s to ask, which the bound would then have let through
    assert len(after) == 1 and after[0].ok is not None


def test_a_token_on_the_wildcard_of_every_scene_locks_no_scene_out():
    """A session of its own declares the coordinator token on `<ns>/*/coordinator`, which every
    scene's liveliness query matches: a coordinator still starts on any scene."""
    sc = make_scenario("overtaking", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, _plain_client(ep) as attacker:
        wildcard = attacker.liveliness().declare_token(keys.coordinator_token(ns, "demo").replace("/demo/", "/*/"))
        time.sleep(0.3)  # the token reaches the host
        assert list(s.liveliness().get(keys.coordinator_token(ns, "demo"), timeout=1.0))  # it matches the query
        svc = CoordinatorService(s, ns, "demo", CoordinatorCore(sc.spec, sc.theta[0], "prior", lambda jobs: None))
        svc.close()
        wildcard.undeclare()


def test_with_a_deadline_the_pool_stopped_mid_episode_costs_no_step_more_than_a_deadline():
    """SIGSTOP both workers mid-episode (one stopped worker costs nothing: the other takes
    copies of its games). Without a deadline a step stalls for the liveliness lease or the query
    timeout, seconds; with one every step still publishes a control: its games fail as late,
    the estimator makes a time update, and the robot follows its previous plan, shifted."""
    from lucidgames.services.sim import episode as ep_module

    cfg = EpisodeConfig(scenario="merging", players=2, method="lucidgames", seed=0, duration_s=3.0, workers=2,
                        namespace=unique_namespace(), listen=(free_endpoint(),), deadline_s=0.13)
    real_pool, pools, stopped = ep_module.WorkerPool, [], []

    def make(*a, **k):
        pools.append(real_pool(*a, **k))
        return pools[-1]

    def on_step(out):
        if out.step == 8:
            for pid in pools[0].pids:
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)

    ep_module.WorkerPool = make
    try:
        ep = run_episode(cfg, on_step=on_step)
    finally:
        ep_module.WorkerPool = real_pool
        for pid in stopped:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
    assert len(stopped) == 2
    assert ep.summary["missed_controls"] == 0 and ep.summary["steps"] == 20
    after = ep.outputs[9:]
    assert all(o.late == o.games and o.update.startswith("skipped") for o in after)
    # the previous plan, shifted, is followed; after two such steps the robot plans alone around
    # the others' straight-line predictions (the stuck fallback), and from then on solves its game
    # here. On a loaded machine the workers can miss deadlines before the stop, so the stuck
    # fallback may come first: a plan not the previous one needs a stuck fallback before it.
    for i, o in enumerate(after):
        assert o.plan_status == "missed_deadline" or any(p.stuck_fallback for p in ep.outputs[:9 + i])
    assert any(o.stuck_fallback for o in ep.outputs)
    assert all(np.all(np.isfinite(o.u)) for o in after)
    # a step took about a deadline, not a lease (seconds): 1 s is far from either
    assert max(o.step_time_s for o in after) < 1.0


def _loop(core, sc, steps: int, skip: int, on_control=None):
    """Beliefs (steps, q) of `core` in the world of `sc`, which moves on by the plan's first
    control; at step `skip` one observation is lost (the next comes two knots on)."""
    from lucidgames.services.sim.simulator import World

    world, means = World(sc, 0), []
    for k in range(steps):
        if k == skip:
            world.advance(np.zeros(2))
        out = core.step(world.observe(), on_control)
        means.append(out.belief.mean.copy())
        world.advance(out.u)
    return np.array(means)


def test_the_estimator_games_solved_ahead_give_the_beliefs_of_the_games_solved_after_each_observation():
    """With real workers, a core that solves each step's sigma-point games ahead (from the
    step before, while the world moves on) and sends its plan alone, urgent, has the beliefs,
    bit for bit, of one that solves them after the observation with the plan: through the
    first steps' batches whose central game goes first, a reselection step, and a lost
    observation (the batch solved ahead for the wrong gap is dropped)."""
    sc = make_scenario("merging", 3, 1)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(2, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(2, TIMEOUT_S)
        calls = []

        def solve(jobs, deadline=None, urgent=False):
            calls.append((len(jobs), urgent, jobs[0].id))
            return d.solve(jobs, deadline=deadline, urgent=urgent)

        plain = _loop(CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", d.solve, theta_true=sc.theta), sc, 14, 9)
        ahead = _loop(CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve, theta_true=sc.theta, pipeline=True),
                      sc, 14, 9)
        lucid_calls = list(calls)
        # robust plans here after the update, around the sigma points' predictions: its batch
        # goes ahead just the same
        cores = [CoordinatorCore(sc.spec, sc.theta[0], "robust", f, theta_true=sc.theta, pipeline=p)
                 for f, p in ((d.solve, False), (solve, True))]
        robust = [_loop(c, sc, 8, 5) for c in cores]
    np.testing.assert_array_equal(ahead, plain)
    np.testing.assert_array_equal(robust[1], robust[0])
    # after the first, every robust step's batch was solved ahead but the lost observation's and the next
    assert cores[0].steps_ahead == 0 and cores[1].steps_ahead == 8 - 3
    calls = lucid_calls
    assert any(n == 1 and jid.endswith("-0") for n, _, jid in calls)  # a central game went first
    assert any(u and n == 2 for n, u, _ in calls)  # the plan twice, warm and from the cold start (a reselection)
    colds = [(n, u) for n, u, jid in calls if jid.endswith("-cold")]
    assert colds and all(c == (1, False) for c in colds)  # the cold start alone, not urgent, beside the steps
    # after the first, every step sent its plan alone, urgent, but the lost observation's and
    # the next one's (its batch was solved ahead for the last gap again, two knots)
    assert sum(u for _, u, _ in calls) == 14 - 3


SLOW_S = 0.6  # [s] what the slow pool adds to each sigma-point batch


def test_the_control_goes_out_before_the_update_waits_for_a_slow_batch():
    """A pool whose sigma-point batches take 0.6 s more than their games (not the central game
    that goes first after a large update: the plan starts from it): a core that solves them
    ahead publishes each control after its plan alone, and the step then waits for the batch;
    the control goes out at least the batch's added time before the step ends, however loaded
    the machine is."""
    sc = make_scenario("merging", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, TIMEOUT_S)

        def slow_pool(jobs, deadline=None, urgent=False):
            rep = d.solve(jobs, deadline=deadline, urgent=urgent)
            if not urgent and len(jobs) > 1:
                time.sleep(SLOW_S)
            return rep

        core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", slow_pool, theta_true=sc.theta, pipeline=True)
        heard = []
        from lucidgames.services.sim.simulator import World

        world = World(sc, 0)
        outs = []
        for _ in range(5):
            t = time.monotonic()
            out = core.step(world.observe(), lambda step, u, plan: heard.append((step, time.monotonic() - t, u)))
            outs.append(out)
            world.advance(out.u)
    assert [h[0] for h in heard] == [o.step for o in outs]
    for (_, at, u), o in zip(heard[2:], outs[2:]):
        np.testing.assert_array_equal(u, o.u)
        assert o.update == "done"
        # the control came before the batch was in (0.1 s of the delay spared for the clocks)
        assert at < o.step_time_s - (SLOW_S - 0.1)
        assert o.control_latency_s < o.step_time_s - (SLOW_S - 0.1)


def test_a_world_on_a_sensors_clock_observes_every_period_and_holds_the_last_control_when_one_is_late():
    """With `period_s` the simulator publishes an observation every period of wall time: a
    coordinator slower than that (every batch 0.25 s against 0.15 s) misses controls, which the
    world answers by holding the last one, and the episode still takes its steps' periods."""
    from lucidgames.services.sim.episode import run_lockstep
    from lucidgames.services.sim.simulator import World

    sc = make_scenario("merging", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d:
        assert d.wait_for_workers(1, TIMEOUT_S)

        def slow(jobs, deadline=None):
            time.sleep(0.25)
            return d.solve(jobs, deadline=deadline)

        for batch, steps, period in ((d.solve, 6, 2 * sc.spec.dt), (slow, 8, sc.spec.dt)):
            core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", batch, theta_true=sc.theta)
            outs = []
            t0 = time.monotonic()
            sim = run_lockstep(s, ns, "demo", core, World(sc, 0), steps, outs.append, period_s=period)
            took = time.monotonic() - t0
            assert len(sim.truth) == steps + 1 and took < steps * period + 1.0
            if batch is slow:
                assert sim.missed_controls >= 3
            else:
                # whether a prompt pool misses a control on a loaded machine is the benchmark's
                # to measure (`bench step --realtime`); here the episode keeps the sensor's clock
                assert 0 <= sim.missed_controls <= steps and took >= steps * period


def test_a_message_past_the_sessions_limit_is_dropped_and_the_link_stays_up():
    from lucidgames.protocol.session import MAX_MESSAGE_BYTES, make_config

    ep = free_endpoint()
    got = []
    with host_session(ep) as a, zenoh.open(make_config(connect=[ep])) as b:
        sub = a.declare_subscriber("t/limit", lambda smp: got.append(len(smp.payload)))
        time.sleep(1.0)
        b.put("t/limit", b"a" * 100)
        b.put("t/limit", b"b" * (MAX_MESSAGE_BYTES + 1))
        # a put drops what its queue has no room for, and the big one may still be leaving
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and len(got) < 2:
            b.put("t/limit", b"c" * 200)
            time.sleep(0.2)
        time.sleep(0.5)
        sub.undeclare()
    assert got[0] == 100 and len(got) >= 2 and set(got[1:]) == {200}


def test_forged_errors_about_every_step_cost_the_world_no_control():
    """A rogue session answers each observation at once with an `error` about its step, as
    the coordinator refusing it would. The world still takes each control that comes soon
    after, so lock-step misses none."""
    from lucidgames.protocol.messages.outputs import ErrorReport, encode_error
    from lucidgames.protocol.session import make_config
    from lucidgames.services.sim.episode import run_lockstep
    from lucidgames.services.sim.simulator import World

    sc = make_scenario("merging", 2, 0)
    ns, ep = unique_namespace(), free_endpoint()
    forged = []
    with host_session(ep) as s, workers(1, ns, ep), Dispatcher(s, ns) as d, \
            zenoh.open(make_config(connect=[ep])) as rogue:
        assert d.wait_for_workers(1, TIMEOUT_S)

        def forge(smp):
            step = codec.unpack(smp.payload.to_bytes())["step"]
            rogue.put(keys.coordinator_error(ns, "demo"), encode_error(ErrorReport("observation", "forged", step)))
            forged.append(step)

        sub = rogue.declare_subscriber(keys.observation(ns, "demo"), forge)
        time.sleep(0.5)
        core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", d.solve, theta_true=sc.theta)
        sim = run_lockstep(s, ns, "demo", core, World(sc, 0), 5, lambda out: None)
        sub.undeclare()
    assert forged[:5] == [0, 1, 2, 3, 4] and sim.missed_controls == 0


def test_a_control_whose_put_was_lost_is_taken_from_the_latest_and_only_for_its_step():
    """A session that never puts the control but serves the latest one to gets, as the
    coordinator does: a lock-step world asks for it after a second of silence and takes it
    for its own step only (the latest answers step 0 throughout)."""
    from lucidgames.protocol.messages import Control, encode_control
    from lucidgames.services.sim.simulator import POLL_S, SimulatorService, World

    ns, ep = unique_namespace(), free_endpoint()
    sc = make_scenario("merging", 2, 0)
    latest = encode_control(Control("demo", 0, np.array([0.5, 0.0]), np.zeros((3, 4))))

    def serve(query):
        query.reply(keys.control(ns, "demo"), latest)
        query.drop()

    with host_session(ep) as s, _plain_client(ep) as other:
        q = other.declare_queryable(keys.control(ns, "demo"), serve)
        sub = other.declare_subscriber(keys.observation(ns, "demo"), lambda smp: None)
        sim = SimulatorService(s, ns, "demo", World(sc, 0), control_timeout_s=3 * POLL_S)
        try:
            t0 = time.monotonic()
            sim.run(1)
            first = time.monotonic() - t0
            sim.run(2)  # the world's step 1 now: the latest is still step 0's
        finally:
            sim.close()
            q.undeclare()
            sub.undeclare()
    assert sim.missed_controls == 1 and len(sim.truth) == 4
    assert POLL_S <= first < 3 * POLL_S
