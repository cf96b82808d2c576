"""Module fixtures the arm-service test files share (import them into a test module to use them)."""

import asyncio
import gc

import grpc
import pytest


@pytest.fixture(scope="module", autouse=True)
def gc_frozen():
    # A full collection in a process that has imported open3d/pinocchio takes 50-150 ms: longer than
    # the watchdog allows this test process's keep-alives (25 ms of wall time at time scale 4).
    # Freezing the objects that exist now keeps collections short (what a daemon should do too).
    gc.collect()
    gc.freeze()
    yield
    gc.unfreeze()


@pytest.fixture(scope="module", autouse=True)
def grpc_aio_engine():
    # grpc.aio runs one poller thread per process while anything holds its engine; take a hold for
    # the rest of the process so the thread-leak check sees a persistent library thread rather
    # than one that comes and goes with each test's channels. (The first init needs a loop.)
    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    try:
        grpc.aio.init_grpc_aio()
    finally:
        asyncio.set_event_loop(None)
        loop.close()
    yield

