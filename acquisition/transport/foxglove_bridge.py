"""Re-serve a station's bus streams as a Foxglove live WebSocket server (``woundscan monitor --foxglove PORT``).

foxglove-sdk's server (Rust, its own threads) speaks the ``foxglove.websocket.v1`` protocol:
Foxglove (app or web) connects to ``ws://HOST:PORT``, sees one advertised channel per
station topic, and subscribes. The bus payloads already are protobuf messages under the schema
names Foxglove renders (``foxglove.PointCloud``, ``foxglove.FrameTransforms`` …,
``acquisition/transport/schemas.py``), so the bridge forwards the received bytes unchanged: no decode,
no re-encode. Each channel carries its schema's FileDescriptorSet, as in the MCAP recording.

Channels: ``/<station>/<suffix>`` for every bus topic (``/ward3/tf``, ``/ward3/scanner/cloud``,
``/ward3/camera/color``, ``/ward3/model``, ``/ward3/nbv/hypotheses``, ``/ward3/log``,
``/ward3/status``, ``/ward3/joint_states``), advertised as soon as the monitor sees the station.
Frame ids are the daemon's (``base``, ``flange``, ``scanner`` …): with several stations, look at
one station's topics per 3D panel.

A message is handed to the server only when a client is subscribed to its channel
(``Channel.has_sinks``); the server keeps a small per-client queue and drops for slow clients,
so a slow browser never stalls the monitor (and the monitor never stalls the daemon).
"""

from __future__ import annotations

import logging

import foxglove
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import PATIENT_DATA_TOPICS, TOPICS
from woundscan.core.errors import WoundscanError

log = logging.getLogger(__name__)


class FoxgloveBridgeError(WoundscanError):
    pass


class FoxgloveBridge:
    """``bridge = FoxgloveBridge(port)``; use ``bridge.forward`` as a ``Monitor`` sink; ``close()``."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "woundscan monitor",
                 images: bool = True) -> None:
        """``images`` False (``monitor --no-images``): the patient-data topics (colour image, scanner
        cloud, model) are not advertised either; a client would otherwise see channels that stay empty."""
        if not 0 <= port <= 65535:
            raise FoxgloveBridgeError(f"--foxglove {port}: not a TCP port (0..65535)")
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as e:  # the port in use, typically
            raise FoxgloveBridgeError(f"Foxglove server on {host}:{port}: cannot start: {e}") from e
        self.host = host
        self.port = self._server.port
        self._channels: dict[str, foxglove.Channel] = {}
        self._schemas: dict[str, foxglove.Schema] = {}
        self.forwarded = 0
        self.images = images

    def _schema(self, name: str) -> foxglove.Schema:
        s = self._schemas.get(name)
        if s is None:
            cls = schemas.MESSAGE_TYPES[name]
            s = self._schemas[name] = foxglove.Schema(name=name, encoding=SchemaEncoding.Protobuf,
                                                      data=build_file_descriptor_set(cls).SerializeToString())
        return s

    def channel(self, station: str, topic: str, schema: str) -> foxglove.Channel:
        key = f"/{station}/{topic}"
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = foxglove.Channel(key, schema=self._schema(schema),
                                                        message_encoding=MessageEncoding.Protobuf,
                                                        metadata={"station": station}, context=self._ctx)
        return ch

    def add_station(self, station: str) -> None:
        """Advertise every topic of a station as soon as it is seen, so a client can subscribe
        before the first frame (a channel created by its first message would miss that message)."""
        for topic, spec in TOPICS.items():
            if self.images or topic not in PATIENT_DATA_TOPICS:
                self.channel(station, topic, spec.schema)

    def forward(self, station: str, topic: str, schema: str, payload: bytes, log_time_ns: int) -> None:
        ch = self.channel(station, topic, schema)
        if ch.has_sinks():
            ch.log(payload, log_time=log_time_ns)
            self.forwarded += 1

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        self._server.stop()
