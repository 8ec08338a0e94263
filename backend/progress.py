"""Progress reporting and cancellation shared by long jobs (CLI bar, Blender panel)."""
from __future__ import annotations

import threading
import time


class Cancelled(Exception):
    """Raised inside a job when its ``Progress`` was cancelled."""


class Progress:
    """Counts steps, shows a tqdm bar when ``enabled``, forwards each step to ``callback``
    (``callback(done, total, message)``), and stops the job when ``cancel()`` is called."""

    def __init__(self, total: int, desc: str = "", enabled: bool = True, callback=None):
        self.total, self.done, self.desc = total, 0, desc
        self.callback = callback
        self.started = time.perf_counter()
        self._cancel = threading.Event()
        self._bar = None
        if enabled:
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True)

    def cancel(self):
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def check(self):
        if self._cancel.is_set():
            raise Cancelled(self.desc or "job")

    @property
    def eta_s(self) -> float | None:
        if self.done == 0:
            return None
        return (time.perf_counter() - self.started) / self.done * (self.total - self.done)

    def step(self, message: str = "", n: int = 1):
        self.check()
        self.done += n
        if self._bar is not None:
            self._bar.set_postfix_str(message)
            self._bar.update(n)
        if self.callback is not None:
            self.callback(self.done, self.total, message)

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
