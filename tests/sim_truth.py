"""Judging the arm by the simulator's truth (the arm server's SimTruth service), for the
fault-injection tests: when did it come to rest, and does it stay still."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import grpc
import numpy as np

from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.mocks.pb import sim_truth_pb2_grpc as sim_pb_grpc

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


class Truth:
    """Sync SimTruth reader (the test's view of where the simulated arm really is)."""

    def __init__(self, address: str) -> None:
        self.channel = grpc.insecure_channel(address)
        self.stub = sim_pb_grpc.SimTruthStub(self.channel)

    def get(self) -> sim_pb.TrueState:
        return self.stub.GetTrueState(sim_pb.TrueStateRequest(), timeout=2.0)

    def inject(self, fault: int, joint: int = 0, duration_s: float = 0.0) -> None:
        assert self.stub.InjectFault(sim_pb.InjectFaultRequest(fault=fault, joint=joint, duration_s=duration_s),
                                     timeout=2.0).ok

    async def aget(self) -> sim_pb.TrueState:
        return await asyncio.to_thread(self.get)  # never block the loop that sends the keep-alives

    async def ainject(self, fault: int, joint: int = 0, duration_s: float = 0.0) -> None:
        await asyncio.to_thread(self.inject, fault, joint, duration_s)

    def close(self) -> None:
        self.channel.close()
