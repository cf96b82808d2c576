import asyncio
import time

from woundscan.acquisition.station.looplag import LoopLagMonitor


async def test_lag_is_measured_and_a_stall_trace_names_the_blocking_function(tmp_path):
    trace = open(tmp_path / "stalls.txt", "w")

    def hogs_the_loop():
        time.sleep(0.25)  # the kind of bug the trace is for: blocking work on the loop thread

    m = LoopLagMonitor(interval_s=0.005, stall_trace=trace, stall_trace_after_s=0.05)
    m.start()
    try:
        await asyncio.sleep(0.05)
        hogs_the_loop()
        await asyncio.sleep(0.05)
    finally:
        await m.stop()
        trace.close()
    s = m.stats()
    assert s["max_ms"] > 200.0 and s["p50_ms"] < 50.0
    text = (tmp_path / "stalls.txt").read_text()
    assert "hogs_the_loop" in text  # caught *during* the stall, not after


async def test_no_trace_without_a_stall(tmp_path):
    trace = open(tmp_path / "stalls.txt", "w")
    m = LoopLagMonitor(interval_s=0.005, stall_trace=trace, stall_trace_after_s=2.0)
    m.start()
    await asyncio.sleep(0.1)
    await m.stop()
    trace.close()
    assert (tmp_path / "stalls.txt").read_text() == ""
    assert m.stats()["samples"] > 5
