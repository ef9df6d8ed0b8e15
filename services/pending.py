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

from .estimator import SigmaBatch


class PendingBatch:
    """`run(on_central)` solves `batch` in a daemon thread; it calls `on_central(result)` with
    the central game's result when it solves that game first (`SigmaBatch.central_first`)."""

    def __init__(self, batch: SigmaBatch, gap: float, run: Callable[[Callable[[GameResult | None], None]], object],
                 deadline=None):
        self.batch, self.gap, self.deadline = batch, gap, deadline  # deadline: a dispatch.Deadline or None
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

