"""Judging the arm by the simulator's truth (the arm server's SimTruth service), for the
fault-injection tests: when did it come to rest, and does it stay still."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import numpy as np

REST_SPEED = 1e-3  # rad/s: every joint slower than this counts as at rest


async def rest_time(get_truth: Callable[[], Awaitable], timeout_s: float = 15.0, hold_s: float = 0.2) -> float:
    """Simulated time at which the arm came to rest and stayed so for ``hold_s`` (polled ~100 Hz)."""
    deadline = time.monotonic() + timeout_s
    first: float | None = None
    while time.monotonic() < deadline:
        st = await get_truth()
        if max(abs(v) for v in st.velocities_rad_s) < REST_SPEED:
            if first is None:
                first = st.backend_time_s
            elif st.backend_time_s - first > hold_s:
                return first
        else:
            first = None
        await asyncio.sleep(0.01)
    raise AssertionError("the arm did not come to rest")


async def assert_still(get_truth: Callable[[], Awaitable], seconds: float = 0.3) -> None:
    q0 = np.array((await get_truth()).positions_rad)
    await asyncio.sleep(seconds)
    q1 = np.array((await get_truth()).positions_rad)
    assert np.abs(q1 - q0).max() < 1e-4, f"the arm moved {np.abs(q1 - q0).max():.2e} rad without a command"


async def moving(get_truth: Callable[[], Awaitable], threshold_rad_s: float = 0.02) -> bool:
    return max(abs(v) for v in (await get_truth()).velocities_rad_s) > threshold_rad_s
