"""Event-loop lag monitor: a task that sleeps a fixed interval and records how late it wakes.

Lag is the best single signal that heavy work leaked onto the loop (registration, NBV, encoding
must run in threads). The supervisor reads ``current_lag_s`` to stop the arm when the loop is too
late to keep its promises (keep-alives, state-age checks).
"""

from __future__ import annotations

import asyncio
import faulthandler
import time
from collections.abc import Callable

import numpy as np


class LoopLagMonitor:
    def __init__(self, interval_s: float = 0.005, on_lag: Callable[[float], None] | None = None,
                 threshold_s: float = 0.050, max_samples: int = 1_000_000,
                 stall_trace: "object | None" = None, stall_trace_after_s: float = 0.05) -> None:
        """``stall_trace``: an open text file; when given, every thread's stack is written to it
        whenever the loop goes ``stall_trace_after_s`` without ticking. It uses ``faulthandler``'s
        C watchdog thread, which needs no GIL, so it catches the culprit *during* the stall (even
        inside a C extension holding the GIL) rather than after it."""
        self.interval_s = interval_s
        self._trace = stall_trace
        self._trace_after_s = stall_trace_after_s
        self.threshold_s = threshold_s
        self._on_lag = on_lag
        self._samples: list[float] = []
        self._max = max_samples
        self._task: asyncio.Task | None = None
        self.current_lag_s = 0.0

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-lag-monitor")

    async def stop(self) -> None:
        if self._trace is not None:
            faulthandler.cancel_dump_traceback_later()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    def reset(self) -> None:
        self._samples.clear()

    async def _run(self) -> None:
        while True:
            t0 = time.perf_counter()
            if self._trace is not None:
                # re-armed on every tick: it fires only if the next tick is this late
                faulthandler.dump_traceback_later(self._trace_after_s + self.interval_s, repeat=False,
                                                  file=self._trace)
            await asyncio.sleep(self.interval_s)
            lag = max(0.0, time.perf_counter() - t0 - self.interval_s)
            self.current_lag_s = lag
            if len(self._samples) < self._max:
                self._samples.append(lag)
            if lag > self.threshold_s and self._on_lag is not None:
                self._on_lag(lag)

    def stats(self) -> dict[str, float]:
        if not self._samples:
            return {"samples": 0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
        a = np.asarray(self._samples) * 1000.0
        return {"samples": int(a.size), "p50_ms": float(np.percentile(a, 50)),
                "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}
