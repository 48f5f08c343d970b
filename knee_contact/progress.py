"""Progress bar of a running gait integration, without touching the integration.

A thread polls the simulated time the right-hand side last saw (``GaitSimulation.t_last``)
a few times a second and moves a tqdm bar on stderr; the integrator's hot path has no
callback. The bar shows only when asked for (the CLI: stderr is a terminal and no
``--json``) and only for runs longer than ``delay`` seconds.
"""

from __future__ import annotations

import sys
import threading
from typing import Any, TextIO


class CycleProgress:
    """Context manager: a tqdm bar of ``sim.t_last`` over ``period`` seconds of simulated time."""

    def __init__(self, sim: Any, period: float, enabled: bool, desc: str = "cycle", file: TextIO | None = None,
                 interval: float = 0.2, delay: float = 0.5):
        self.sim, self.period, self.enabled = sim, float(period), enabled
        self.desc, self.file, self.interval, self.delay = desc, file or sys.stderr, interval, delay
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bar = None

    def __enter__(self) -> CycleProgress:
        if not self.enabled:
            return self
        from tqdm import tqdm

        self._bar = tqdm(total=100.0, desc=self.desc, unit="%", file=self.file, leave=False, delay=self.delay,
                         bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining} (simulated time)")
        self._thread = threading.Thread(target=self._poll, name="cycle-progress", daemon=True)
        self._thread.start()
        return self

    def _update(self) -> None:
        assert self._bar is not None
        done = min(100.0, max(0.0, 100.0 * float(getattr(self.sim, "t_last", 0.0)) / (self.period or 1.0)))
        if done > self._bar.n:
            self._bar.update(done - self._bar.n)

    def _poll(self) -> None:
        while not self._stop.wait(self.interval):
            self._update()

    def __exit__(self, *exc) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        if exc[0] is None:
            self._bar.update(100.0 - self._bar.n)
        self._bar.close()
