"""A sigma-point batch solved ahead, while the coordinator waits for its next observation.

The estimator's games of step t are played from the state of step t-1 at the belief of step
t-1: everything they need is known when step t-1 ends. The coordinator starts them then, in a
thread of their own, and at step t waits only for its plan before the control goes out; the
measurement update follows, once the batch is in.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from lucidgames.protocol.messages import GameResult
from lucidgames.services.dispatch.deadline import Deadline
from lucidgames.services.estimation.estimator import SigmaBatch

from .games import Games
from .state import GAMES_SHARE, StepClock


class PendingBatch:
    """`run(on_central)` solves `batch` in a daemon thread; it calls `on_central(result)` with
    the central game's result when it solves that game first (`SigmaBatch.central_first`)."""

    def __init__(self, batch: SigmaBatch, gap: float, run: Callable[[Callable[[GameResult | None], None]], object],
                 deadline: Deadline | None = None):
        self.batch, self.gap, self.deadline = batch, gap, deadline
        self.started = time.monotonic()
        self._done, self._central_in = threading.Event(), threading.Event()
        self._central: GameResult | None = None
        self._value, self._error = None, None
        threading.Thread(target=self._run, args=(run,), daemon=True, name="lucidgames-pending-batch").start()

    @property
    def x_prev(self) -> np.ndarray:
        return self.batch.x_prev

    def _on_central(self, result: GameResult | None) -> None:
        self._central = result
        self._central_in.set()

    def _run(self, run) -> None:
        try:
            self._value = run(self._on_central)
        except BaseException as exc:  # raised again in the thread that waits for it
            self._error = exc
        finally:
            self._central_in.set()
            self._done.set()

    def central(self) -> GameResult | None:
        """The central game's result once it is in, if the batch solves it first; else None at once."""
        if not self.batch.central_first:
            return None
        self._central_in.wait()
        return self._central

    def result(self):
        """What `run` returned (a BatchReport and what goes with it), once the batch is in."""
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value



class SolvedAhead:
    """The next step's batch, solved ahead: `start` it when a step ends, `take` it when the next
    observation comes (only if it was started from that observation's previous state for its gap;
    any other is dropped, its answers come to nobody). `taken` counts the steps that had one."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._pending: PendingBatch | None = None
        self.taken = 0

    def start(self, batch: SigmaBatch, games: Games, clock: StepClock) -> None:
        """Solve `batch`, for an observation `batch.gap` knots on, in a thread of its own."""
        due = clock.next_games_due()
        deadline = None if due is None else Deadline(due)
        self._pending = PendingBatch(batch, batch.gap, lambda on_central: games.sigma(
            batch, deadline=deadline, on_central=on_central), deadline)

    def drop(self) -> None:
        self._pending = None

    def take(self, gap: float | None, prev_x: np.ndarray | None, clock: StepClock) -> PendingBatch | None:
        p, self._pending = self._pending, None
        if p is None or gap is None or gap != p.gap or prev_x is None or not np.array_equal(p.x_prev, prev_x):
            return None
        if p.deadline is not None:
            # now it is known: as for a batch sent at this observation, but never less time than
            # that from the batch's own start (an observation that queued behind the step before)
            p.deadline.move(max(clock.games_due, p.started + GAMES_SHARE * clock.deadline_s))
        self.taken += 1
        return p
