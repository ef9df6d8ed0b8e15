"""A batch's deadline that another thread may move while the batch runs."""

from __future__ import annotations

import threading
from typing import Callable


class Deadline:
    """When a batch's games must be in (time.monotonic() [s]). The estimator's games solved ahead
    learn theirs only when the observation they are for arrives: that thread calls `move`, and
    every callback given to `watch` hears of it (the dispatcher wakes its wait). Games sent
    before a move keep the budgets they were sent with."""

    def __init__(self, at: float):
        self._at = float(at)
        self._lock = threading.Lock()  # guards _at and _watchers: the mover's and the batch's threads
        self._watchers: list[Callable[[], None]] = []

    @property
    def at(self) -> float:
        with self._lock:
            return self._at

    def move(self, at: float) -> None:
        with self._lock:
            self._at = float(at)
            watchers = list(self._watchers)
        for wake in watchers:
            wake()

    def watch(self, wake: Callable[[], None]) -> Callable[[], None]:
        """Call `wake()` after every move from now on; returns the function that stops it."""
        with self._lock:
            self._watchers.append(wake)

        def unwatch() -> None:
            with self._lock:
                if wake in self._watchers:
                    self._watchers.remove(wake)

        return unwatch
