"""`lucidgames fuzz`: property-based fuzzing of every endpoint a client can reach, against a
real worker process and a real coordinator service over Zenoh on loopback.

Each case is a valid message with one part replaced by junk, removed, or joined by an unknown
key, or bytes that are no message at all. The property: every input gets an answer or a counted
refusal (a worker request: its replies or an error reply; an observation: a control or an
error report; a belief query: one reply), nothing crashes, nothing hangs, and afterwards the
service still answers a valid input correctly.
"""

from __future__ import annotations

import dataclasses
import queue
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
import zenoh

from lucidgames.protocol import codec, keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.messages import (BUSY_PREFIX, REFUSAL_PREFIX, GameJob, SolveRequest, decode_control,
                                          decode_observation, decode_solve_reply, encode_observation, encode_solve_request, error_step)
from lucidgames.protocol.session import direct_callback, make_config
from lucidgames.workers.solver import solve_game

from lucidgames.services.coordinator.core import CoordinatorCore
from lucidgames.services.coordinator.service import CoordinatorService
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.dispatch.pool import WorkerPool
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.sim.simulator import World

ENDPOINTS = ("worker", "observation", "belief")
ANSWER_TIMEOUT_S = 30.0  # [s] two games at the 10 s budget, and a margin


@dataclass
class FuzzCounts:
    """What came of the cases of one endpoint."""

    endpoint: str
    cases: int = 0
    answered: int = 0  # a reply, a control, a published error
    refused: int = 0  # of those, a refusal (an error reply or an error report)
    silent: int = 0  # no answer in ANSWER_TIMEOUT_S: a hang or a drop
    crashes: int = 0  # the worker process died
    unsendable: int = 0  # inputs Zenoh itself will not send (a selector it cannot parse)
    after_ok: bool = False  # a valid input was answered correctly after the cases
    seconds: float = 0.0
    worker_rss_kib: tuple[int, int] = (0, 0)  # before and after
    examples: list[str] = field(default_factory=list)  # a few of the silent inputs

    @property
    def passed(self) -> bool:
        return self.silent == 0 and self.crashes == 0 and self.after_ok


def _junk_strategy():
    from hypothesis import strategies as st
    from hypothesis.extra import numpy as hnp

    arrays = hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.uint8]),
                        hnp.array_shapes(min_dims=0, max_dims=4, max_side=6))
    return st.one_of(st.none(), st.booleans(), st.integers(-(2 ** 63), 2 ** 64 - 1),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40), st.binary(max_size=64),
                     st.lists(st.floats(allow_nan=True), max_size=6), st.lists(st.text(max_size=4), max_size=6),
                     st.dictionaries(st.text(max_size=8), st.integers(), max_size=3), arrays)


def _paths(value, prefix=()) -> list[tuple]:
    """Every place inside a decoded message: dict keys and list items, arrays as leaves."""
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:8]):
            out += _paths(v, prefix + (i,))
    return out


def _mutated(base: dict, path: tuple, how: str, junk):
    msg = codec.unpack(codec.pack(base))
    parent = msg
    for p in path[:-1]:
        parent = parent[p]
    last = path[-1]
    if how == "delete" and isinstance(parent, dict):
        del parent[last]
    elif how == "extra" and isinstance(parent, dict):
        parent[f"unknown_{last}"] = junk
    else:
        parent[last] = junk
    return msg


def case_strategy(base: dict):
    """Payloads (bytes) around the valid message `base`."""
    from hypothesis import strategies as st

    paths = _paths(base)

    @st.composite
    def mutated(draw):
        msg = _mutated(base, draw(st.sampled_from(paths)), draw(st.sampled_from(["replace", "delete", "extra"])),
                       draw(_junk_strategy()))
        try:
            return codec.pack(msg)
        except (TypeError, ValueError, OverflowError):
            return codec.pack(base)

    return st.one_of(mutated(), mutated(), mutated(), st.binary(max_size=256),
                     st.builds(lambda b: b"{" + b, st.binary(max_size=64)))


def run_cases(strategy, n: int, seed: int, one_case) -> None:
    """`one_case(payload)` for n examples of `strategy`, generated only (no shrinking: nothing
    here raises; the counts are the result)."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed

    @hseed(seed)
    @settings(max_examples=n, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def go(payload):
        one_case(payload)

    go()


def _rss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    except (OSError, StopIteration):
        return 0


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class FuzzBench:
    """A host session, one real worker process and a coordinator service on loopback."""

    def __init__(self, players: int = 2):
        self.ns, self.scene = "fuzz" + uuid.uuid4().hex[:8], "demo"
        ep = _free_endpoint()
        self.session = zenoh.open(make_config(listen=[ep], host=True))
        self.pool = WorkerPool(1, self.ns, connect=[ep])
        self.disp = Dispatcher(self.session, self.ns)
        if not self.disp.wait_for_workers(1, 60.0):
            self.close()
            raise RuntimeError("fuzz: the worker did not start")
        self.worker_key = keys.worker_solve(self.ns, self.disp.live_workers()[0])
        self.sc = make_scenario("merging", players, 1)
        self.world = World(self.sc, 1)
        self.service = self._coordinator()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.service.serve, args=(self.stop,), daemon=True)
        self.thread.start()
        self.answers: queue.SimpleQueue = queue.SimpleQueue()
        k = keys
        self._subs = [self.session.declare_subscriber(k.control(self.ns, self.scene),
                                                      direct_callback(lambda s: self.answers.put(("control", s)))),
                      self.session.declare_subscriber(k.coordinator_error(self.ns, self.scene),
                                                      direct_callback(lambda s: self.answers.put(("error", s))))]

    def _coordinator(self) -> CoordinatorService:
        sc = self.sc
        core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", self.disp.solve, theta_true=sc.theta)
        return CoordinatorService(self.session, self.ns, self.scene, core)

    @property
    def worker_pid(self) -> int:
        return self.pool.pids[0]

    def close(self) -> None:
        if hasattr(self, "stop"):
            self.stop.set()
            self.thread.join(10.0)
            for s in self._subs:
                s.undeclare()
            self.service.close()
        self.disp.close()
        self.pool.stop()
        self.session.close()


def _worker_base() -> tuple[dict, list[GameJob]]:
    jobs = []
    for seed in (1, 2):
        sc = make_scenario("merging", 2, seed)
        jobs.append(GameJob(f"g{seed}", GameProblem(sc.spec, sc.x0, sc.theta)))
    return codec.unpack(encode_solve_request(SolveRequest("fuzz", tuple(jobs)))), jobs


def fuzz_worker(bench: FuzzBench, n: int, seed: int) -> FuzzCounts:
    c = FuzzCounts("worker")
    base, jobs = _worker_base()
    pid = bench.worker_pid
    bench.disp.solve(jobs)  # the worker's workspaces for these shapes exist before the baseline
    c.worker_rss_kib = (_rss_kib(pid), 0)

    def one(payload: bytes) -> None:
        c.cases += 1
        replies = list(bench.session.get(bench.worker_key, payload=payload, timeout=ANSWER_TIMEOUT_S,
                                         consolidation=zenoh.ConsolidationMode.NONE))
        good = [r for r in replies if r.ok is not None and _decodes(r.ok.payload.to_bytes())]
        refusals = [r for r in replies if r.err is not None and
                    r.err.payload.to_bytes().decode(errors="replace").startswith((REFUSAL_PREFIX, BUSY_PREFIX))]
        if good or refusals:
            c.answered += 1
            c.refused += bool(refusals)
        else:
            c.silent += 1
            if len(c.examples) < 5:
                c.examples.append(payload[:200].hex())
        if bench.pool.procs[0].poll() is not None:
            c.crashes += 1
            raise RuntimeError("fuzz: the worker died")

    t0 = time.perf_counter()
    run_cases(case_strategy(base), n, seed, one)
    c.seconds = time.perf_counter() - t0
    c.worker_rss_kib = (c.worker_rss_kib[0], _rss_kib(pid))
    rep = bench.disp.solve(jobs)
    c.after_ok = all(rep.results[j.id].solved and np.array_equal(rep.results[j.id].X, solve_game(j.problem).X)
                     for j in jobs)
    return c


def _decodes(data: bytes) -> bool:
    try:
        decode_solve_reply(data)
        return True
    except DecodeError:
        return False


def _observation_base(bench: FuzzBench, step: int, t: float) -> dict:
    obs = dataclasses.replace(bench.world.observe(), scene=bench.scene, step=step, t=t)
    return codec.unpack(encode_observation(obs))


def _await_answer(bench: FuzzBench, timeout_s: float = ANSWER_TIMEOUT_S):
    """("control", Control) or ("error", step or None); None if nothing came."""
    try:
        kind, sample = bench.answers.get(timeout=timeout_s)
    except queue.Empty:
        return None
    data = sample.payload.to_bytes()
    return (kind, decode_control(data)) if kind == "control" else (kind, error_step(data))


def fuzz_observation(bench: FuzzBench, n: int, seed: int) -> FuzzCounts:
    """Fuzzed observations around the world's own, in lock-step: the world advances under each
    control it gets, so the valid cases make an episode and the junk falls between its steps."""
    from hypothesis import strategies as st

    c = FuzzCounts("observation")
    dt = bench.sc.spec.dt
    state = {"step": 0, "t": 0.0}  # of the next observation: past every one taken
    draw_base = st.builds(lambda: _observation_base(bench, state["step"], state["t"]))

    def one(data) -> None:
        payload = data.draw(case_strategy(data.draw(draw_base)))
        c.cases += 1
        bench.session.put(keys.observation(bench.ns, bench.scene), payload)
        got = _await_answer(bench)
        if got is None:
            c.silent += 1
            if len(c.examples) < 5:
                c.examples.append(payload[:200].hex())
            return
        c.answered += 1
        if got[0] == "error":
            c.refused += 1
            return
        taken = decode_observation(payload, bench.sc.spec.n_players)  # it was taken: it decodes
        bench.world.advance(got[1].u)
        state["step"], state["t"] = taken.step + 1, max(taken.t, state["t"]) + dt

    t0 = time.perf_counter()
    run_cases(st.data(), n, seed, one)
    c.seconds = time.perf_counter() - t0
    c.after_ok = _observation_still_right(bench, state["step"], state["t"])
    return c


def _observation_still_right(bench: FuzzBench, step: int, t: float) -> bool:
    """After the cases: a reset observation is answered with the control a fresh coordinator
    gives the same observation."""
    obs = dataclasses.replace(bench.world.observe(), scene=bench.scene, step=step, t=t, reset=True)
    while _await_answer(bench, 0.2) is not None:  # answers of the last cases still on their way
        pass
    bench.session.put(keys.observation(bench.ns, bench.scene), encode_observation(obs))
    got = _await_answer(bench)
    if got is None or got[0] != "control":
        return False
    sc = bench.sc
    fresh = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", bench.disp.solve, theta_true=sc.theta)
    want = fresh.step(dataclasses.replace(obs, reset=False))
    return bool(np.allclose(got[1].u, want.u, rtol=0, atol=1e-9))


def fuzz_belief(bench: FuzzBench, n: int, seed: int) -> FuzzCounts:
    """Belief queries with fuzzed selector parameters and payloads: each gets one reply."""
    from hypothesis import strategies as st

    c = FuzzCounts("belief")
    key = keys.belief(bench.ns, bench.scene)
    params = st.one_of(st.just(""), st.sampled_from(["format=json", "format=msgpack", "format=xml", "format="]),
                       st.text(max_size=60).map(lambda t: t.replace("#", "")))
    strategy = st.tuples(params, st.one_of(st.none(), st.binary(max_size=256)))

    def one(case) -> None:
        p, payload = case
        c.cases += 1
        try:
            replies = list(bench.session.get(f"{key}?{p}" if p else key, payload=payload, timeout=ANSWER_TIMEOUT_S))
        except (zenoh.ZError, ValueError, TypeError):
            c.unsendable += 1
            return
        if len(replies) == 1 and (replies[0].ok is not None or replies[0].err is not None):
            c.answered += 1
            c.refused += replies[0].err is not None
        else:
            c.silent += 1
            if len(c.examples) < 5:
                c.examples.append(repr(p)[:200])

    t0 = time.perf_counter()
    run_cases(strategy, n, seed, one)
    c.seconds = time.perf_counter() - t0
    time.sleep(0.5)  # the coordinator's rate bound on gets refills after the flood
    replies = list(bench.session.get(key, timeout=5.0))
    c.after_ok = len(replies) == 1 and replies[0].ok is not None and "mean" in codec.unpack(
        replies[0].ok.payload.to_bytes())
    return c


FUZZERS = {"worker": fuzz_worker, "observation": fuzz_observation, "belief": fuzz_belief}


def fuzz(endpoints: list[str], cases: int, seed: int = 0) -> list[FuzzCounts]:
    unknown = sorted(set(endpoints) - set(ENDPOINTS))
    if unknown or cases < 1:
        raise ValueError(f"fuzz: endpoints from {ENDPOINTS} (got unknown {unknown}) and cases >= 1")
    bench = FuzzBench()
    try:
        return [FUZZERS[e](bench, cases, seed) for e in endpoints]
    finally:
        bench.close()
