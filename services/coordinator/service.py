"""The coordinator as a Zenoh service: observations in; control, belief and prediction out; the
belief served to any client's get."""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from typing import Callable, Iterator, Protocol

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import ENCODINGS, DecodeError, encode_as
from lucidgames.protocol.messages import (MAX_OBSERVATION_BYTES, BeliefReport, Control, ErrorReport, Prediction,
                                          StepStatus, belief_map, control_map, decode_observation, error_map,
                                          oversized_observation, prediction_map, status_map)
from lucidgames.protocol.session import direct_callback

from lucidgames.protocol.messages import Observation
from lucidgames.services.coordinator.core import StepOutput
from lucidgames.services.estimation.hypotheses import HYPOTHESES


CLAIM_TIMEOUT_S = 1.0  # [s] to hear of another coordinator's token for the scene
# observations waiting for the service thread at most; a flood drops the oldest (only the newest
# gets a step), so neither memory nor the wait for the next control grows with it
INBOX_MAX = 64
# gets of the latest outputs and the belief answered a second, with a burst: each answer is
# Zenoh's work and the encoding's on the coordinator's own cores, so a viewer's flood is refused
# (with a reply saying so) instead of stretching the steps
QUERY_RATE_HZ = 50.0
QUERY_BURST = 20


class RateBound:
    """A token bucket: `take()` is True at most `rate` [1/s] times a second on average, and
    `burst` times at once."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst = float(rate), float(burst)
        self._tokens, self._at = float(burst), time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
            self._at = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class Coordinator(Protocol):
    """What the service needs of a coordinator: `CoordinatorCore`, or `TrackedCoordinator` over
    vehicles known by id."""

    @property
    def players(self) -> int | None:
        """The rows an observation must have (None: any number)."""

    def step(self, obs: Observation, on_control: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
             received: float | None = None) -> StepOutput:
        """One observation's step; raises ValueError for an observation it refuses."""

    def fresh(self) -> "Coordinator":
        """A coordinator as this one was built (a scene's reset)."""

    def interim_control(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, str]:
        """(control (2,), planned states (N, 4), fallback) for an observation skipped for a newer one."""

    def belief_view(self) -> tuple[list, list[str], np.ndarray, np.ndarray]:
        """(agents, parameter names, mean (q,), covariance (q, q)) as served to clients."""


def scene_has_coordinator(session: zenoh.Session, namespace: str, scene: str,
                          timeout_s: float = CLAIM_TIMEOUT_S) -> bool:
    """Whether a coordinator holds the scene's liveliness token (heard within timeout_s [s]).
    Only the exact key counts: a token on a wildcard such as `<ns>/*/coordinator` matches every
    scene's query, and would otherwise lock every scene out."""
    key = keys.coordinator_token(namespace, scene)
    return any(r.ok is not None and str(r.ok.key_expr) == key
               for r in session.liveliness().get(key, timeout=timeout_s))


def belief_snapshot(core: Coordinator, scene: str, out: StepOutput | None) -> dict:
    agents, names, mean, cov = core.belief_view()
    return belief_map(BeliefReport(scene=scene, step=-1 if out is None else out.step, t=0.0 if out is None else out.t,
                                   agents=tuple(agents), param_names=tuple(names), mean=mean, cov=cov))


class CoordinatorService:
    """Binds a core to Zenoh: observations in; control, belief, prediction and report out, in
    `output_format` (a key of `codec.ENCODINGS`), each put with its encoding; a get on any of
    them answers the latest, in the format its `?format=` asks (MessagePack by default)."""

    def __init__(self, session: zenoh.Session, namespace: str, scene: str, core: Coordinator,
                 on_step: Callable[[StepOutput], None] | None = None, output_format: str = "msgpack"):
        if output_format not in ENCODINGS:
            raise ValueError(f"output format {output_format!r}: one of {sorted(ENCODINGS)}")
        self.session, self.ns, self.scene, self.core, self.on_step = session, namespace, scene, core, on_step
        self.fmt = output_format
        token_key = keys.coordinator_token(namespace, scene)
        # two coordinators on one scene would answer each observation twice, with two beliefs
        if scene_has_coordinator(session, namespace, scene):
            raise RuntimeError(f"scene {scene!r} in namespace {namespace!r} has a coordinator already ({token_key})")
        self._token = session.liveliness().declare_token(token_key)
        # (arrival [s], payload, or the size of one too large to keep)
        self._inbox: queue.Queue[tuple[float, bytes | int]] = queue.Queue(INBOX_MAX)
        self._dropped = 0  # written on Zenoh's thread, under self._lock
        self._lock = threading.Lock()
        self._belief_key = keys.belief(namespace, scene)
        # the latest map published on each output key, served to gets (the belief before any step too)
        self._latest: dict[str, dict] = {self._belief_key: belief_snapshot(core, scene, None)}
        # key -> the latest's encodings by format, each made once (a put replaces the whole map)
        self._encoded: dict[str, dict[str, bytes]] = {self._belief_key: {}}
        self._queries = RateBound(QUERY_RATE_HZ, QUERY_BURST)
        self._sub = session.declare_subscriber(keys.observation(namespace, scene), direct_callback(self._on_obs))
        served = (self._belief_key, keys.control(namespace, scene), keys.prediction(namespace, scene),
                  keys.step_report(namespace, scene))
        self._queryables = [session.declare_queryable(k, self._latest_reply(k)) for k in served]
        self.errors = 0
        self.skipped = 0  # valid observations passed over for a newer one that queued behind them

    def _on_obs(self, sample: zenoh.Sample):
        size = len(sample.payload)
        item = (time.monotonic(), size if size > MAX_OBSERVATION_BYTES else sample.payload.to_bytes())
        while True:
            try:
                self._inbox.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._inbox.get_nowait()
                    with self._lock:
                        self._dropped += 1
                except queue.Empty:
                    pass

    @property
    def dropped(self) -> int:
        """Observations dropped unread from a full inbox, so far."""
        with self._lock:
            return self._dropped

    def _decode(self, payload: bytes | int) -> Observation:
        """This scene's observation in `payload` (an int: the size of one too large to keep)."""
        if isinstance(payload, int):
            raise DecodeError(oversized_observation(payload))
        obs = decode_observation(payload, self.core.players)
        if obs.scene != self.scene:
            raise DecodeError(f"observation.scene: {obs.scene!r} is not this coordinator's {self.scene!r}")
        return obs

    def _latest_reply(self, key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            with self._lock:
                msg, encoded = self._latest.get(key), self._encoded.get(key)
            try:
                fmt = query.parameters.get("format") or "msgpack"
                if fmt not in ENCODINGS:
                    query.reply_err(f"unknown format {fmt!r}; use msgpack or json".encode())
                elif not self._queries.take():
                    query.reply_err(f"busy: more than {QUERY_RATE_HZ:g} gets a second of this coordinator's "
                                    "outputs; ask again later".encode())
                elif msg is None:
                    query.reply_err(f"nothing published on {key} yet: the coordinator has had no observation".encode())
                else:
                    body = encoded.get(fmt)
                    if body is None:
                        body = encoded[fmt] = encode_as(msg, fmt)
                    query.reply(key, body, encoding=zenoh.Encoding(ENCODINGS[fmt]))
            finally:
                query.drop()
        return on_query

    def _put(self, key: str, msg: dict, keep: bool = True) -> None:
        """Publish `msg` in the service's format, and keep it for gets unless told not to."""
        body = encode_as(msg, self.fmt)
        if keep:
            with self._lock:
                self._latest[key], self._encoded[key] = msg, {self.fmt: body}
        self.session.put(key, body, encoding=zenoh.Encoding(ENCODINGS[self.fmt]))

    def _error(self, message: str, step: int | None = None):
        self.errors += 1
        # each error is about one observation: there is no latest to serve
        self._put(keys.coordinator_error(self.ns, self.scene), error_map(ErrorReport("observation", message, step)),
                  keep=False)

    def handle(self, payload: bytes | int, received: float | None = None) -> StepOutput | None:
        """One observation's step (`received`: when it came, time.monotonic() [s]); the control
        is published as soon as it is chosen, the belief and prediction after the update."""
        step = None
        ns, sc = self.ns, self.scene

        def publish_control(step: int, u: np.ndarray, plan: np.ndarray) -> None:
            self._put(keys.control(ns, sc), control_map(Control(sc, step, u, plan)))

        try:
            obs = self._decode(payload)
            step = obs.step
            if obs.reset:
                self.core = self.core.fresh()
            out = self.core.step(obs, publish_control, received)
        except (DecodeError, ValueError) as exc:
            self._error(str(exc), step)
            return None
        except Exception as exc:  # a bug in one step must not stop the service
            self._error(f"step failed: {type(exc).__name__}: {exc}", step)
            return None
        self._put(self._belief_key, belief_snapshot(self.core, sc, out))
        ell = out.ellipses
        other_ids, X_others = ((), None) if out.others is None else out.others
        sigma = out.sigma_trajectories
        self._put(keys.prediction(ns, sc), prediction_map(Prediction(
            scene=sc, step=out.step, t=out.t, X_mean=out.prediction,
            X_sigma=sigma if sigma is not None else np.zeros((0,) + out.prediction.shape),
            ellipse_centers=None if ell is None else ell.centers, ellipse_shapes=None if ell is None else ell.shapes,
            ids=out.in_game, other_ids=other_ids, X_others=X_others,
            hypotheses=HYPOTHESES if out.weights is not None else (), weights=out.weights)))
        self._put(keys.step_report(ns, sc), status_map(self._status(out)))
        if self.on_step is not None:
            self.on_step(out)
        return out

    def _status(self, out: StepOutput) -> StepStatus:
        fallback = out.fallback or ("constant velocity" if out.stuck_fallback else
                                    "robust without ellipses" if out.robust_fallback else "")
        return StepStatus(scene=self.scene, step=int(out.step), t=float(out.t), players=int(out.prediction.shape[0]),
                          games=int(out.games), failed=int(out.failed), redispatched=int(out.redispatched),
                          update=out.update, inflated=tuple(out.inflated), plan_status=str(out.plan_status),
                          nis=() if out.nis is None else tuple(float(v) for v in out.nis),
                          information=() if out.information is None else
                          tuple(tuple(float(v) for v in row) for row in out.information),
                          fallback=fallback, reselected=bool(out.reselected), skipped_observations=self.skipped,
                          refused_observations=self.errors, step_time_s=float(out.step_time_s), late=int(out.late),
                          in_game=out.in_game, out_of_game=out.out_of_game,
                          control_latency_s=float(out.control_latency_s), dropped_observations=self.dropped)

    def newest(self, first: tuple[float, bytes | int]) -> tuple[float, bytes | int] | None:
        """`first` (arrival [s], payload) and whatever queued behind it while a step ran: a
        source that publishes faster than the steps run would otherwise be answered later and
        later. Only the newest valid observation gets a step (the estimator measures across the
        gap); the ones that do not decode are reported as errors."""
        pending = [first]
        while True:
            try:
                pending.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        if len(pending) == 1:
            return first
        best, best_step, valid = None, None, []
        for item in pending:
            try:
                obs = self._decode(item[1])
            except (DecodeError, ValueError) as exc:
                self._error(str(exc))
                continue
            valid.append((item, obs))
            if best is None or obs.step > best_step:
                best, best_step = item, obs.step
        # a step already taken, or one that came twice, is refused as `handle` would refuse it
        prev, seen = self.core.prev_step, {best_step}
        for item, obs in valid:
            if item is best:
                continue
            if obs.step in seen:
                self._error(f"observation: step {obs.step} came more than once", obs.step)
            elif not obs.reset and obs.step <= prev:
                self._error(f"observation: step {obs.step} is not after {prev}", obs.step)
            else:
                seen.add(obs.step)
                self.skipped += 1
                self._interim(obs)
        return best

    def _interim(self, obs: Observation) -> None:
        """A skipped observation still gets a control at once, and a report that says how."""
        try:
            u, plan, why = self.core.interim_control(obs)
        except ValueError as exc:
            self._error(f"skipped for a newer observation, no control: {exc}", obs.step)
            return
        ns, sc = self.ns, self.scene
        self._put(keys.control(ns, sc), control_map(Control(sc, obs.step, u, plan)))
        status = StepStatus(scene=sc, step=int(obs.step), t=float(obs.t), players=int(len(obs.x)), games=0, failed=0,
                            redispatched=0, update="none: skipped for a newer observation", inflated=(),
                            plan_status="skipped", fallback=why, reselected=False, skipped_observations=self.skipped,
                            refused_observations=self.errors, step_time_s=0.0, dropped_observations=self.dropped)
        self._put(keys.step_report(ns, sc), status_map(status))

    def serve(self, stop: threading.Event):
        while not stop.is_set():
            try:
                item = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            item = self.newest(item)
            if item is not None:
                self.handle(item[1], item[0])

    def close(self):
        self._sub.undeclare()
        for q in self._queryables:
            q.undeclare()
        self._token.undeclare()


@contextlib.contextmanager
def serving(session: zenoh.Session, namespace: str, scene: str, core: Coordinator,
            on_step: Callable[[StepOutput], None] | None = None,
            output_format: str = "msgpack") -> Iterator[CoordinatorService]:
    """A coordinator service answering on a thread of its own until the block ends, then closed.

    Threads: Zenoh's callback thread only queues the observations it receives (and answers
    belief queries from a snapshot under a lock); this service thread takes them one at a time
    and runs every step; a batch solved ahead runs on a thread of its own (the core's
    `SolvedAhead`), the dispatcher's replies come back on Zenoh's threads as queued events."""
    service = CoordinatorService(session, namespace, scene, core, on_step=on_step, output_format=output_format)
    stop = threading.Event()
    th = threading.Thread(target=service.serve, args=(stop,), daemon=True, name="lucidgames-coordinator")
    th.start()
    try:
        yield service
    finally:
        stop.set()
        th.join(10.0)
        service.close()
