"""The Foxglove bridge of ``woundscan monitor --foxglove``: what a WebSocket client is offered."""

from __future__ import annotations

import asyncio
import json

import pytest
import websockets

from woundscan.acquisition.transport.bus import PATIENT_DATA_TOPICS, TOPICS
from woundscan.acquisition.transport.foxglove_bridge import FoxgloveBridge, FoxgloveBridgeError


async def _advertised(url: str, settle_s: float = 1.0) -> set[str]:
    topics: set[str] = set()
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        try:
            while True:
                msg = await asyncio.wait_for(ws.recv(), settle_s)
                if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                    topics |= {ch["topic"] for ch in json.loads(msg)["channels"]}
        except asyncio.TimeoutError:
            return topics


@pytest.mark.parametrize("images", [True, False])
async def test_a_station_is_advertised_with_every_topic_it_may_show(images):
    """Every station topic is advertised when the station is seen, before its first message; a
    monitor without the image grant (``--no-images``) offers no patient-data channel, not empty ones."""
    bridge = FoxgloveBridge(0, images=images)
    try:
        bridge.add_station("ward1")
        got = await _advertised(bridge.url)
        expected = {f"/ward1/{t}" for t in TOPICS if images or t not in PATIENT_DATA_TOPICS}
        assert got == expected, (sorted(got ^ expected))
        assert images or not any(t.removeprefix("/ward1/") in PATIENT_DATA_TOPICS for t in got)
    finally:
        await asyncio.to_thread(bridge.close)


def test_a_bad_port_is_named():
    with pytest.raises(FoxgloveBridgeError, match="--foxglove 70000: not a TCP port"):
        FoxgloveBridge(70000)
