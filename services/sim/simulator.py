"""The world: ideal agents that each solve the game with their own true parameters and noisy
estimates of the others', unicycle dynamics with process noise, and noisy observations.

The coordinator sees only the observation messages, so a real robot's perception can take
the simulator's place.
"""

from __future__ import annotations

import queue
import time
from typing import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import Observation, decode_control, encode_observation, error_step
from lucidgames.protocol.session import direct_callback
from lucidgames.workers import dynamics
from lucidgames.protocol.game import GameProblem
from lucidgames.workers.layout import shift_duals
from lucidgames.protocol.solution import SolverOptions
from lucidgames.workers.solver import solve_game

from lucidgames.services.coordinator.service import scene_has_coordinator
from lucidgames.services.scene.scenarios import Scenario
from lucidgames.services.sim.late_control import late_control


# The paper's world: "the other vehicles are modeled as ideal agents solving the dynamic game
# with knowledge of the true parameters". The harder one: each driver solves a game of its own
# with noisy estimates of the others' objectives, which the estimator's model does not know.
PAPER_WORLD = "paper"
NOISY_BELIEFS_WORLD = "noisy-beliefs"
WORLDS = (PAPER_WORLD, NOISY_BELIEFS_WORLD)


OBSERVE = ("full", "positions")  # what the world observes of the others


@dataclass(frozen=True)
class WorldOptions:
    world: str = PAPER_WORLD  # one of WORLDS
    dynamics_std: tuple[float, float, float, float] = (0.02, 0.02, 0.002, 0.02)  # per step [m] [m] [rad] [m/s]
    observation_std: tuple[float, float, float, float] = (0.03, 0.03, 0.005, 0.03)
    # noisy-beliefs world: each agent's error on the others' (speed [m/s], lane [m], log
    # aggressiveness); the estimator, which models agents as knowing the others' objectives,
    # ends biased by about this
    others_std: tuple[float, float, float] = (0.5, 0.15, 0.15)
    solver: SolverOptions = field(default_factory=lambda: SolverOptions(tol_stationarity=1e-2, tol_feasibility=1e-4,
                                                                        max_iterations=30))
    # "positions": the others are observed as a perception stack sees them, by position alone,
    # with `position_noise_m` [m] of noise (None: observation_std's); the robot by its odometry
    observe: str = "full"
    position_noise_m: float | None = None

    def __post_init__(self):
        if self.world not in WORLDS:
            raise ValueError(f"world: unknown {self.world!r}; choose one of {list(WORLDS)}")
        if self.observe not in OBSERVE:
            raise ValueError(f"observe: unknown {self.observe!r}; choose one of {list(OBSERVE)}")
        if self.position_noise_m is not None and not (np.isfinite(self.position_noise_m)
                                                      and 0.0 <= self.position_noise_m <= 2.0):
            raise ValueError(f"position noise: need 0 to 2 m, got {self.position_noise_m}")


def _true_clearance(spec, x: np.ndarray, robot: bool) -> float:
    """Smallest distance minus radii [m] over the pairs with the robot (robot=True) or
    over the pairs of agents (robot=False)."""
    r = np.asarray(spec.radii)
    best = np.inf
    for i in range(len(r)):
        for j in range(i + 1, len(r)):
            if (i == 0) == robot:
                best = min(best, float(np.linalg.norm(x[i, :2] - x[j, :2]) - r[i] - r[j]))
    return best


class World:
    def __init__(self, scenario: Scenario, seed: int, options: WorldOptions = WorldOptions()):
        self.sc, self.opts = scenario, options
        self.spec = scenario.spec
        self.rng = np.random.default_rng(seed + 7919)
        self.x = scenario.x0.copy()
        self.t, self.step_index = 0.0, 0
        M = self.spec.n_players
        self.seen = []  # seen[i]: the parameters agent i assumes for everyone (its own are true)
        for i in range(M):
            th = scenario.theta.copy()
            for j in range(M):
                if j != i:
                    e = self.rng.normal(0.0, options.others_std)
                    th[j] = (max(0.0, th[j, 0] + e[0]), th[j, 1] + e[1], th[j, 2] * np.exp(e[2]))
            self.seen.append(th)
        self.warm: list = [None] * M

    def observe(self) -> Observation:
        o = self.opts
        noise = self.rng.normal(0.0, o.observation_std, size=self.x.shape)
        if o.observe == "full":
            return Observation("", self.step_index, self.t, self.x + noise)
        # the same draws as a full observation, the others' positions scaled to their noise
        sp = o.observation_std[0] if o.position_noise_m is None else o.position_noise_m
        noise[1:, :2] *= sp / o.observation_std[0]
        x = self.x + noise
        x[1:, 2:] = np.nan
        std = np.full(len(x), sp)
        std[0] = o.observation_std[0]
        return Observation("", self.step_index, self.t, x, position_std=std)

    def clearance(self) -> float:
        """The robot's clearance to the nearest agent [m]."""
        return _true_clearance(self.spec, self.x, robot=True)

    def agent_clearance(self) -> float:
        """The smallest clearance between two agents [m] (inf with one agent)."""
        return _true_clearance(self.spec, self.x, robot=False)

    def advance(self, u_robot: np.ndarray) -> None:
        """One step of every car: the robot applies u_robot (2,), each driver its own first
        control, then the dynamics noise."""
        M, dt = self.spec.n_players, self.spec.dt
        u = np.zeros((M, 2))
        u[0] = u_robot
        if self.opts.world == PAPER_WORLD:
            # one joint game at everyone's true parameters, the robot's true objective included
            u[1:] = self._first_controls(0, self.sc.theta)[1:]
        else:
            for i in range(1, M):
                u[i] = self._first_controls(i, self.seen[i])[i]
        b = self.spec.bounds
        u[:, 0] = np.clip(u[:, 0], -b.yaw_rate_max, b.yaw_rate_max)
        u[:, 1] = np.clip(u[:, 1], b.accel_min, b.accel_max)
        nxt = dynamics.step(self.x, u, dt) + self.rng.normal(0.0, self.opts.dynamics_std, size=self.x.shape)
        nxt[:, 3] = np.maximum(nxt[:, 3], 0.0)
        self.x = nxt
        self.t += dt
        self.step_index += 1

    def _first_controls(self, slot: int, theta: np.ndarray) -> np.ndarray:
        """(M, 2) every player's first control of the game at `theta` from the current state,
        warm-started from that game's last solution (kept in `slot`); zeros where unsolvable."""
        ws, wd = self.warm[slot] if self.warm[slot] is not None else (None, None)
        sol = solve_game(GameProblem(self.spec, self.x, theta), ws, self.opts.solver, wd)
        if not np.all(np.isfinite(sol.U)):
            return np.zeros((self.spec.n_players, 2))
        self.warm[slot] = (dynamics.shift_plan(sol.X, sol.U, self.spec.dt),
                           shift_duals(sol.dual_dynamics, sol.dual_inequality, self.spec.n_knots))
        return sol.U[:, 0]


WAIT_WARNING_S = 5.0  # [s] of waiting for a control between two warnings
REFUSAL_GRACE_S = 0.5  # [s] a control still taken after an error about its step
# A put reaches only the subscribers its session knows of, so one sent while routes settle
# through a router is lost: the first observation waits for the route, and a lock-step wait
# asks for the latest control after each POLL_S of silence.
ROUTE_WAIT_S = 5.0  # [s] at most
POLL_S = 1.0  # [s]


class SimulatorService:
    """Lockstep over Zenoh: publish an observation, wait for the robot's control, advance."""

    def __init__(self, session: zenoh.Session, namespace: str, scene: str, world: World,
                 control_timeout_s: float = 60.0, warn: Callable[[str], None] | None = None,
                 where: str = "the embedded default"):
        """`warn` hears, every WAIT_WARNING_S of a wait for a control, what is waited for and
        whether a coordinator holds the scene (`where`: the endpoints connected to)."""
        self.session, self.ns, self.scene, self.world = session, namespace, scene, world
        self.timeout = control_timeout_s
        self._pub = session.declare_publisher(keys.observation(namespace, scene))
        self._warn, self._where = warn, where
        self._controls: queue.Queue = queue.Queue()
        self._sub = session.declare_subscriber(keys.control(namespace, scene),
                                               direct_callback(lambda s: self._controls.put(s.payload.to_bytes())))
        # a coordinator that refused an observation says so; its control will not come
        self._refused: queue.Queue = queue.Queue()
        self._sub_err = session.declare_subscriber(keys.coordinator_error(namespace, scene),
                                                   direct_callback(lambda s: self._refused.put(s.payload.to_bytes())))
        self.missed_controls = 0
        self.braked = 0  # missed controls the robot answered with the minimal-risk manoeuvre
        self.truth: list[dict] = []

    def _refused_step(self, step: int) -> bool:
        while True:
            try:
                if error_step(self._refused.get_nowait()) == step:
                    return True
            except queue.Empty:
                return False

    def _wait_control(self, step: int, until: float | None = None):
        """The control for `step`, or None on timeout (at `until`, time.monotonic() [s], if
        given) or `REFUSAL_GRACE_S` after the coordinator refused it."""
        deadline = time.monotonic() + self.timeout if until is None else until
        warn_at = time.monotonic() + WAIT_WARNING_S
        poll_at = time.monotonic() + POLL_S if until is None else float("inf")
        while time.monotonic() < deadline:
            if self._warn is not None and time.monotonic() >= warn_at:
                warn_at += WAIT_WARNING_S
                self._warn(self._waiting(step, deadline))
            if time.monotonic() >= poll_at:
                poll_at = time.monotonic() + POLL_S
                c = self._latest_control(step)
                if c is not None:
                    return c
            if self._refused_step(step):
                # anyone may put an error: it shortens the wait, but a control that comes soon
                # after is still taken
                deadline = min(deadline, time.monotonic() + REFUSAL_GRACE_S)
            try:
                c = decode_control(self._controls.get(timeout=max(0.0, min(0.05, deadline - time.monotonic()))))
            except (queue.Empty, DecodeError):
                continue
            if c.scene == self.scene and c.step == step:
                return c
        return None

    def _latest_control(self, step: int):
        """The coordinator's latest control if it is the one for `step`, else None."""
        for r in self.session.get(keys.control(self.ns, self.scene), timeout=0.5):
            try:
                c = decode_control(r.ok.payload.to_bytes()) if r.ok is not None else None
            except DecodeError:
                continue
            if c is not None and c.scene == self.scene and c.step == step:
                return c
        return None

    def _await_route(self) -> None:
        end = time.monotonic() + min(self.timeout, ROUTE_WAIT_S)
        while not self._pub.matching_status.matching and time.monotonic() < end:
            time.sleep(0.01)

    def _waiting(self, step: int, deadline: float) -> str:
        token = keys.coordinator_token(self.ns, self.scene)
        held = scene_has_coordinator(self.session, self.ns, self.scene, 0.5)
        who = "a coordinator holds the scene" if held else f"no coordinator holds {token}"
        return (f"no control for step {step} on {keys.control(self.ns, self.scene)} yet ({who}; connected to "
                f"{self._where}); waiting {max(0.0, deadline - time.monotonic()):.0f} s more (--control-timeout)")

    def run(self, steps: int, progress=None, stop=None, period_s: float | None = None) -> None:
        """Lock-step: each observation waits for the control of the one before. With
        `period_s`, a sensor's clock: an observation every `period_s` of wall time, and a
        control not in by the next one is missed: the robot then reads on the newest control's
        plan while it is fresh, and brakes in its lane after that (`late_control`)."""
        last, last_t = None, None
        self._await_route()
        t0 = time.monotonic()
        for k in range(steps + 1):
            if period_s is not None:
                time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
            w = self.world
            obs = w.observe()
            self.truth.append({"step": w.step_index, "t": w.t, "x": w.x.copy(), "obs": obs.x.copy(),
                               "clearance": w.clearance(), "agent_clearance": w.agent_clearance()})
            if w.step_index == steps:
                break
            self._pub.put(encode_observation(replace(obs, scene=self.scene)))
            c = self._wait_control(obs.step, None if period_s is None else t0 + (k + 1) * period_s)
            if c is None:
                self.missed_controls += 1
                u, braking = late_control(w.spec, last, last_t, w.t, w.x)
                self.braked += braking
            else:
                u, last, last_t = c.u, c, w.t
            w.advance(u)
            if progress is not None:
                progress()
            if stop is not None and stop.is_set():
                break

    def close(self):
        self._sub.undeclare()
        self._sub_err.undeclare()
        self._pub.undeclare()
