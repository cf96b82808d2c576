"""The Zenoh bus: live telemetry out, operator commands in (key space: docs/keyspace.md).

Zenoh 1.x has no asyncio API and runs callbacks on its own threads, so this module is the one
place that bridges threads and the event loop:

* ``Bus.publish`` only enqueues (never blocks the loop, callable from any thread). Worker
  threads do the ``put``: for *frames* (clouds, images, model, hypotheses: per-topic ring,
  newest wins, drops counted; ``CongestionControl.DROP`` at low priority, so a slow link or
  monitor sheds frames instead of stalling the scan) one thread serialises the next frame while
  another puts the previous one; one thread for *state* (status, joints, tf, log: deep bounded
  queue; ``BLOCK`` at ``INTERACTIVE_HIGH`` so state is never silently lost on a healthy link).
  Serialisation happens in the workers too.
* Commands are queryables (the caller gets an answer). The zenoh callback only parses and
  validates the JSON payload — a malformed command is answered at once with an error naming the
  field — and hands valid ones to the event loop with ``loop.call_soon_threadsafe``; the reply is
  sent from a worker thread.
* Subscribers (``BusClient.subscribe``) read a ``zenoh.handlers.RingChannel`` on a reader thread,
  so a slow consumer only ever sees the newest frames and can never back-pressure the publisher.

No patient identifiers ever appear in a key: keys are ``woundscan/<station>/<fixed suffix>``,
``station`` must match ``STATION_PATTERN`` and only the topics in ``TOPICS`` can be published.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Literal

import zenoh
from google.protobuf.message import Message
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from woundscan.acquisition.transport import schemas
from woundscan.core.config import StrictModel, format_validation_error
from woundscan.acquisition.station.malloc import keep_freed_memory  # noqa: F401  (re-exported: the bus applies it)
from woundscan.core.errors import ConfigError, WoundscanError

log = logging.getLogger(__name__)

STATION_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"
_STATION_RE = re.compile(STATION_PATTERN)
KEY_ROOT = "woundscan"
ENDPOINT_RE = re.compile(r"^(tcp|tls|udp|quic|unixsock-stream|ws)/\S+$")

_zenoh_log_once = threading.Lock()
_zenoh_log_done = False


def init_zenoh_logging() -> None:
    global _zenoh_log_done
    with _zenoh_log_once:
        if not _zenoh_log_done:
            zenoh.init_log_from_env_or("error")
            _zenoh_log_done = True


# --- errors ---------------------------------------------------------------------------------

class BusError(WoundscanError):
    """The bus could not do what was asked (not started, closed, session failure)."""


class BusTimeout(BusError):
    """Nobody answered within the timeout (no station with that name is up, or it is stuck)."""


class CommandRejected(BusError):
    """The station answered a command with an error. ``reply`` is the decoded error reply."""

    def __init__(self, command: str, reply: dict[str, Any]) -> None:
        self.command = command
        self.reply = reply
        err = reply.get("error") or {}
        self.kind = err.get("kind", "unknown")
        self.field = err.get("field")
        super().__init__(f"cmd/{command} rejected ({self.kind}): {err.get('message', reply)}")


class CommandError(WoundscanError):
    """Raised by a command handler to refuse a command with a clear reason (sent back as ``rejected``)."""


# --- key space ------------------------------------------------------------------------------

@dataclass(frozen=True)
class TopicSpec:
    suffix: str  # key under woundscan/<station>/
    schema: str  # protobuf full name of the payload
    kind: Literal["frame", "state"]
    doc: str


TOPICS: dict[str, TopicSpec] = {t.suffix: t for t in (
    TopicSpec("status", "woundscan.Status", "state", "daemon state, fault, progress; also a queryable"),
    TopicSpec("joint_states", "woundscan.JointState", "state", "measured arm joints"),
    TopicSpec("tf", "foxglove.FrameTransforms", "state", "base→flange, flange→scanner/color/depth transforms"),
    TopicSpec("log", "foxglove.Log", "state", "daemon log lines (INFO and above)"),
    TopicSpec("scanner/cloud", "foxglove.PointCloud", "frame", "latest scan, downsampled, scanner frame"),
    TopicSpec("camera/color", "foxglove.CompressedImage", "frame", "vision-module colour, JPEG"),
    TopicSpec("model", "foxglove.PointCloud", "frame", "fused model so far, base frame"),
    TopicSpec("nbv/hypotheses", "foxglove.SceneUpdate", "frame", "scored view hypotheses, base frame"),
    TopicSpec("bundle/ready", "woundscan.BundleReady", "state", "a scan's handoff bundle is complete (once per scan)"),
    TopicSpec("analysis/result", "woundscan.AnalysisResult", "state",
              "result summary of the offline analysis of a bundle (woundscan analyze --watch)"),
)}

# Topics that carry images or surface scans of the patient (personal health data): a site's
# router sends them only to monitors granted ``images`` (acquisition/transport/router.py).
PATIENT_DATA_TOPICS = frozenset({"camera/color", "scanner/cloud", "model"})


class CommandModel(StrictModel):
    """Base of the command payloads: unknown fields are errors, and types are strict (pydantic
    strict mode): ``"3"`` or ``true`` is not an integer, so ``{"max_views": true}`` cannot start a
    1-view scan. A JSON integer is accepted for a float field."""

    model_config = ConfigDict(**StrictModel.model_config, strict=True)


class StartCommand(CommandModel):
    """``cmd/start``: begin one scan from the current (operator-set) arm pose.

    The simulated bench's phantom and seed are not command fields: the bench's processes are built
    for one scene at start (``woundscan daemon --sim --scene/--seed``), so a command asking for
    another would have to be refused anyway (``SIM_ONLY_START_FIELDS``).
    """

    request_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:-]{1,64}$",
                                   description="caller's id, echoed in the reply (no patient data)")
    max_views: int | None = Field(None, ge=1, le=50, description="view budget for this scan")
    time_budget_s: float | None = Field(None, gt=0.0, le=3600.0, description="wall-time budget for this scan")


# fields an operator might expect from `woundscan scan`: refused with the reason, not "unknown setting"
SIM_ONLY_START_FIELDS = ("scene", "seed")


class AbortCommand(CommandModel):
    """``cmd/abort``: stop the arm, end the scan, keep the data acquired so far."""

    request_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:-]{1,64}$")
    # a closed set instead of free text: nothing typed at the bedside ends up in the recording
    reason: Literal["operator", "patient_moved", "clinical", "equipment", "other"] = "operator"


class AckFaultCommand(CommandModel):
    """``cmd/ack_fault``: acknowledge the latched fault shown in ``status.fault`` (must match)."""

    request_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:-]{1,64}$")
    fault: str = Field(min_length=1, max_length=200, description="the fault text being acknowledged")


class RecoverCommand(CommandModel):
    """``cmd/recover``: bring joints left beyond the gate's position margin back inside, slowly, while
    the operator holds the enabling device (the gate's recovery rules; every other rule applies)."""

    request_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:-]{1,64}$")


COMMANDS: dict[str, type[CommandModel]] = {"start": StartCommand, "abort": AbortCommand, "ack_fault": AckFaultCommand,
                                           "recover": RecoverCommand}

CommandHandler = Callable[[str, BaseModel], Awaitable["dict[str, Any] | BaseModel | None"]]


def check_station(station: str) -> str:
    if not isinstance(station, str) or not _STATION_RE.match(station):
        raise ConfigError(f"station {station!r}: must match {STATION_PATTERN} (a device name, never a patient, "
                          "bed or room identifier)")
    return station


def topic_key(station: str, topic: str) -> str:
    if topic not in TOPICS:
        raise BusError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})")
    return f"{KEY_ROOT}/{check_station(station)}/{TOPICS[topic].suffix}"


def command_key(station: str, name: str) -> str:
    if name not in COMMANDS:
        raise BusError(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
    return f"{KEY_ROOT}/{check_station(station)}/cmd/{name}"


def alive_key(station: str) -> str:
    return f"{KEY_ROOT}/{check_station(station)}/alive"


DEFAULT_MAX_COMMAND_BYTES = 64 * 2**10


def check_command_size(name: str, size: int, limit: int) -> None:
    """Refuse a payload over ``limit`` bytes before anything reads it (raises ``CommandPayloadError``)."""
    if size > limit:
        raise CommandPayloadError(f"cmd/{name}: payload is {size} bytes, more than the limit of {limit} bytes "
                                  f"(bus.max_command_bytes); a command is a small JSON object", None)


def parse_command(name: str, payload: bytes, *, max_bytes: int = DEFAULT_MAX_COMMAND_BYTES) -> BaseModel:
    """Validate a command payload (UTF-8 JSON object; empty = ``{}``; at most ``max_bytes``).
    Raises ``CommandPayloadError``."""
    model = COMMANDS.get(name)
    if model is None:
        raise CommandPayloadError(f"unknown command {name!r}", None)
    check_command_size(name, len(payload), max_bytes)
    if payload.strip():
        try:
            data = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CommandPayloadError(f"cmd/{name}: payload is not UTF-8 JSON: {e}", None) from None
    else:
        data = {}
    if not isinstance(data, dict):
        raise CommandPayloadError(f"cmd/{name}: payload must be a JSON object, got {type(data).__name__}", None)
    if model is StartCommand:
        for f in SIM_ONLY_START_FIELDS:
            if f in data:
                raise CommandPayloadError(
                    f"cmd/start: {f}: not a command field: the simulated bench's scene and seed are chosen when "
                    f"the bench starts (woundscan daemon --sim --scene NAME --seed N), and a hardware station "
                    f"has neither", f)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]["loc"]
        raise CommandPayloadError(format_validation_error(e, f"cmd/{name}"),
                                  ".".join(str(p) for p in first) or None) from None


class CommandPayloadError(WoundscanError):
    def __init__(self, message: str, field: str | None) -> None:
        super().__init__(message)
        self.field = field


# --- configuration --------------------------------------------------------------------------

class BusTlsConfig(StrictModel):
    """``[bus.tls]``: mutual TLS. Every peer must present a certificate signed by ``ca_certificate``;
    the certificate's common name is what the ACL (``operator_common_names``) matches."""

    ca_certificate: str = Field(min_length=1, description="PEM file of the CA that signs every bus certificate")
    certificate: str = Field(min_length=1, description="this session's PEM certificate")
    private_key: str = Field(min_length=1, description="this session's PEM private key (PKCS#8 or SEC1)")
    verify_name_on_connect: bool = Field(True, description="check the listener's certificate matches the host name")


class BusConfig(StrictModel):
    """``[bus]`` section: the Zenoh session and the bus's own queues.

    Defaults are safe for a bench: peer mode with multicast and gossip scouting off, so the
    daemon talks only to the endpoints listed here. Remote monitors should connect in client mode
    to a router (scouting peers can bypass a router's ACL).
    """

    station: str = Field("bench", pattern=STATION_PATTERN, description="station name used in every key")
    mode: Literal["peer", "client", "router"] = Field("peer", description="zenoh session mode")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to")
    multicast_scouting: bool = Field(False, description="zenoh multicast scouting (keep off on hospital networks)")
    gossip_scouting: bool = Field(False, description="zenoh gossip scouting")
    shm_pool_size_bytes: int = Field(0, ge=0, le=4 * 2**30,
                                     description="shared-memory pool for same-host peers, 0 = off. Off by "
                                                 "default: with a 256 MiB pool, 38 MB frames went 0.15-0.46x "
                                                 "of loopback TCP (bench/bench_zenoh.py), and remote monitors "
                                                 "never use it. If enabled, size it above one frame "
                                                 "(zenoh's 16 MiB default is not)")
    frame_queue_depth: int = Field(2, ge=1, le=64, description="frames kept per frame topic before the oldest drops")
    frame_send_timeout_s: float = Field(
        0.05, gt=0.0, le=10.0,
        description="how long a frame whose first fragment got onto the link may take to get all its "
                    "fragments queued before zenoh drops it (DROP congestion control; zenoh's default 50 ms). "
                    "Enough for the frames the daemon publishes (downsampled clouds, JPEG, the model: tens of "
                    "fragments). Full-resolution 38 MB frames are 600 fragments: 50 ms dropped 11 of 13 on "
                    "loopback, 0.5 s delivers them (bench/bench_zenoh.py). The price: a monitor that stalls "
                    "mid-frame costs the frames thread up to this long per frame, and with 0.5 s the "
                    "slow-subscriber test's live rate fell below 0.6x in 1 of 6 runs (state and commands have "
                    "their own thread and queue)")
    frame_tx_queue_batches: int = Field(
        16, ge=1, le=16,
        description="zenoh transmit queue of the frames' priority (DATA_LOW, used by frames only), in "
                    "batches of up to 64 KiB per link; zenoh's default is 2, its maximum 16. A 38 MB frame is "
                    "~600 batches: with 2 the put thread and zenoh's tx thread hand over every 128 KiB, with "
                    "16 the sender's CPU per full frame fell 16-29 % and Bus.publish went 0.31 -> 0.42x of "
                    "loopback TCP (bench/bench_zenoh.py, 4 runs, one frames thread). Costs at most 1 MiB "
                    "per link")
    link_send_buffer_bytes: int = Field(
        4 * 2**20, ge=0, le=2**30,
        description="SO_SNDBUF of the session's tcp/ and tls/ links (0 = the OS default, autotuned from 16 KiB). "
                    "The raw TCP baseline of bench/bench_zenoh.py uses the same 4 MiB (Linux caps it at "
                    "net.core.wmem_max). With it zenoh's tx thread can hand a frame's batches to the kernel "
                    "ahead of the receiver, so the frames queue empties sooner: Bus.publish of 38 MB frames "
                    "0.41 -> 0.51x of loopback TCP (median of 8 runs on a loaded host), and no run had a "
                    "frame dropped by zenoh (without: 4 of 8 runs put one frame more than arrived)")
    malloc_keep_bytes: int = Field(
        256 * 2**20, ge=0, le=2**31 - 1,
        description="let glibc's malloc keep up to this much freed memory for reuse instead of returning "
                    "frame-sized buffers to the kernel (process-wide; 0 = glibc defaults). With the defaults "
                    "every 38 MB frame is serialised and copied into fresh pages the kernel must fault in and "
                    "zero: 4-5x the cost of the copy itself (bench/bench_zenoh.py)")
    state_queue_depth: int = Field(1024, ge=16, le=100_000,
                                   description="state messages kept per topic while the link is stalled")
    command_timeout_s: float = Field(10.0, gt=0.0, le=600.0, description="longest a command handler may take")
    max_command_bytes: int = Field(
        DEFAULT_MAX_COMMAND_BYTES, ge=256, le=16 * 2**20,
        description="largest command payload accepted, in bytes; a bigger one is refused from its length "
                    "alone, before it is decoded or parsed (a 50 MB invalid cmd/start parsed in the zenoh "
                    "callback held the GIL long enough for 360-390 ms gaps in joint_states)")
    tls: BusTlsConfig | None = Field(None, description="mutual TLS (required on a hospital network)")
    operator_common_names: list[str] = Field(
        default_factory=list,
        description="certificate common names allowed to send commands; non-empty turns the ACL on: "
                    "everyone else gets telemetry, status and liveliness only (requires tls)")
    zenoh_settings: dict[str, Any] = Field(default_factory=dict,
                                           description="extra zenoh settings: config path → JSON value (ACL, TLS, ...)")

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            if not ENDPOINT_RE.match(ep):
                raise ValueError(f"{ep!r} is not a zenoh endpoint like tcp/127.0.0.1:7447")
        return v

    @model_validator(mode="after")
    def _security(self) -> "BusConfig":
        if self.operator_common_names and self.tls is None:
            raise ValueError("operator_common_names needs tls: the ACL's subjects are certificate common names")
        if self.tls is not None:
            plain = [ep for ep in self.listen + self.connect if not ep.startswith(("tls/", "quic/"))]
            if plain:
                raise ValueError(f"with tls set every endpoint must be tls/ or quic/ (a plain endpoint would "
                                 f"bypass authentication): {plain}")
        return self


def command_acl(station: str, operator_common_names: list[str]) -> dict[str, Any]:
    """The zenoh ``access_control`` block: deny by default; telemetry, the status queryable and
    liveliness for every authenticated peer; commands only for the operators' certificates.

    Keys are listed exactly (no wildcards beyond ``cmd/*``): zenoh matches plain keys fastest.
    """
    telemetry = [topic_key(station, t) for t in TOPICS]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "telemetry", "permission": "allow", "flows": ["egress", "ingress"],
             "messages": ["put", "delete", "declare_subscriber"], "key_exprs": telemetry},
            {"id": "status", "permission": "allow", "flows": ["egress", "ingress"],
             "messages": ["query", "reply", "declare_queryable"], "key_exprs": [topic_key(station, "status")]},
            {"id": "alive", "permission": "allow", "flows": ["egress", "ingress"],
             "messages": ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
             "key_exprs": [alive_key(station)]},
            {"id": "commands", "permission": "allow", "flows": ["egress", "ingress"],
             "messages": ["query", "reply", "declare_queryable"],
             "key_exprs": [f"{KEY_ROOT}/{station}/cmd/{name}" for name in COMMANDS]},
        ],
        "subjects": [{"id": "operators", "cert_common_names": list(operator_common_names)},
                     {"id": "authenticated"}],  # no constraint: mTLS already admitted only the CA's certificates
        "policies": [{"rules": ["telemetry", "status", "alive"], "subjects": ["authenticated"]},
                     {"rules": ["commands"], "subjects": ["operators"]}],
    }


def frame_link_settings(frame_send_timeout_s: float, frame_tx_queue_batches: int,
                        link_send_buffer_bytes: int) -> dict[str, Any]:
    """The zenoh transport settings that decide how fast big frames cross a link (see the
    ``BusConfig`` fields of the same names). A daemon's session and the site router both need them:
    the router relays every frame from a station to its monitors over links of its own."""
    settings: dict[str, Any] = {
        # only frames use DROP: once a frame's first fragment is on the link, give the rest time
        # to follow on a healthy link (zenoh's wait_before_drop, 1 ms, still drops a frame that
        # meets a full queue)
        "transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments": int(
            frame_send_timeout_s * 1e6),
        "transport/link/tx/queue/size/data_low": frame_tx_queue_batches,
    }
    if link_send_buffer_bytes > 0:
        settings["transport/link/tcp/so_sndbuf"] = link_send_buffer_bytes
        settings["transport/link/tls/so_sndbuf"] = link_send_buffer_bytes
    return settings


def make_zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """Build the session config in code (``insert_json5`` per key), so nothing depends on a file."""
    c = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": cfg.mode,
        "listen/endpoints": cfg.listen,
        "connect/endpoints": cfg.connect,
        "scouting/multicast/enabled": cfg.multicast_scouting,
        "scouting/gossip/enabled": cfg.gossip_scouting,
        "transport/shared_memory/enabled": cfg.shm_pool_size_bytes > 0,
        **frame_link_settings(cfg.frame_send_timeout_s, cfg.frame_tx_queue_batches, cfg.link_send_buffer_bytes),
    }
    if cfg.shm_pool_size_bytes > 0:
        settings["transport/shared_memory/transport_optimization/pool_size"] = cfg.shm_pool_size_bytes
    if cfg.tls is not None:
        for name in ("ca_certificate", "certificate", "private_key"):
            f = getattr(cfg.tls, name)
            if not os.path.isfile(f):
                raise ConfigError(f"bus.tls.{name} = {f!r}: file does not exist")
        settings.update({
            "transport/link/tls/root_ca_certificate": cfg.tls.ca_certificate,
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/listen_certificate": cfg.tls.certificate,
            "transport/link/tls/listen_private_key": cfg.tls.private_key,
            "transport/link/tls/connect_certificate": cfg.tls.certificate,
            "transport/link/tls/connect_private_key": cfg.tls.private_key,
            "transport/link/tls/verify_name_on_connect": cfg.tls.verify_name_on_connect,
        })
    if cfg.operator_common_names:
        settings["access_control"] = command_acl(cfg.station, cfg.operator_common_names)
    settings.update(cfg.zenoh_settings)
    for key, value in settings.items():
        try:
            c.insert_json5(key, json.dumps(value))
        except Exception as e:  # zenoh raises ZError; name the setting
            raise ConfigError(f"bus.zenoh_settings: cannot set {key} = {value!r}: {e}") from e
    return c


def site_client_config(router: list[str] | str, tls: BusTlsConfig, *, station: str = "bench",
                       **kw: Any) -> BusConfig:
    """A client of a site router (``woundscan router``): client mode, scouting off, mutual TLS.

    Daemons, operator consoles and monitors of a site all use this; the router's ACL decides what
    each may do by the common name of ``tls.certificate``. Zenoh clients reconnect to the router
    by themselves after it restarts, and re-declare their subscribers, queryables and tokens.
    """
    return BusConfig(station=station, mode="client", connect=[router] if isinstance(router, str) else list(router),
                     tls=tls, **kw)


def loopback_config(*, listen_port: int | None = None, connect_port: int | None = None,
                    mode: Literal["peer", "client"] = "peer", station: str = "bench",
                    shm_pool_size_bytes: int = 0, frame_send_timeout_s: float | None = None) -> BusConfig:
    """A config for tests and the bench: scouting off, explicit ``tcp/127.0.0.1`` endpoints.

    Shared memory is off by default so loopback behaves like the network a remote monitor
    uses (with SHM, same-host frames bypass TCP and its back-pressure).
    """
    extra = {} if frame_send_timeout_s is None else {"frame_send_timeout_s": frame_send_timeout_s}
    return BusConfig(station=station, mode=mode, shm_pool_size_bytes=shm_pool_size_bytes,
                     listen=[f"tcp/127.0.0.1:{listen_port}"] if listen_port else [],
                     connect=[f"tcp/127.0.0.1:{connect_port}"] if connect_port else [], **extra)


# --- process memory -------------------------------------------------------------------------



# --- the publisher side ---------------------------------------------------------------------

class _Outbox:
    """Per-topic bounded queues drained by one thread; when a topic is full its oldest item drops.

    With ``prepare``, sending is a two-stage pipeline: the queue's thread runs ``prepare`` (for
    frames: serialise and copy into a ``zenoh.ZBytes``, both holding the GIL) and hands the result
    to a second thread that runs ``send`` (the ``put``, which waits for the link without the GIL).
    Frame k+1 is then serialised while frame k is still going out, instead of after it: for 38 MB
    frames serialising and the copy were 30-55 % of the frames thread's wall time per frame
    (bench/bench_zenoh.py).
    The hand-off holds one prepared item, and the next leaves the ring only once it is taken, so
    a sent frame is at most one ``put`` older than it would be with one thread and the ring still
    decides what drops.
    """

    def __init__(self, name: str, capacity: dict[str, int], send: Callable[[str, Any], int],
                 prepare: Callable[[str, Any], Any] | None = None) -> None:
        self._cv = threading.Condition()
        self._queues: dict[str, deque] = {t: deque() for t in capacity}
        self._capacity = capacity
        self._order: deque[str] = deque()  # one token per queued item: rough global FIFO
        self._send = send
        self._prepare = prepare
        self._ready: deque[tuple[str, Any]] = deque()  # prepared, waiting for the sender (at most one)
        self._preparing_done = False  # the queue's thread has exited: the sender drains and exits too
        self._closing = False
        self.published: Counter[str] = Counter()  # accepted by put()
        self.sent: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()
        self.bytes: Counter[str] = Counter()
        self._thread = threading.Thread(target=self._run, name=f"woundscan-bus-{name}", daemon=True)
        self._sender: threading.Thread | None = None
        if prepare is not None:
            self._sender = threading.Thread(target=self._run_sender, name=f"woundscan-bus-{name}-put", daemon=True)
            self._sender.start()
        self._thread.start()

    def put(self, topic: str, item: Any) -> bool:
        """Enqueue; returns False if an older item of the topic was dropped to make room."""
        with self._cv:
            if self._closing:
                raise BusError("bus is closed")
            q = self._queues[topic]
            self.published[topic] += 1
            evicted = len(q) >= self._capacity[topic]
            if evicted:
                q.popleft()
                self.dropped[topic] += 1
            else:
                self._order.append(topic)
            q.append(item)
            self._cv.notify_all()
        return not evicted

    def pending(self) -> int:
        """Items queued or prepared and not yet being sent."""
        with self._cv:
            return len(self._order) + len(self._ready)

    def _send_counted(self, topic: str, item: Any) -> None:
        try:
            n = self._send(topic, item)
            self.sent[topic] += 1
            self.bytes[topic] += n
        except Exception as e:  # a failed put must not kill the worker; it is counted and logged
            self.failed[topic] += 1
            log.warning("bus: put on %s failed: %s: %s", topic, type(e).__name__, e)

    def _run(self) -> None:
        try:
            while True:
                with self._cv:
                    # with two stages, take the next item only once the hand-off is free: until
                    # then it stays in the ring, where a newer one can still replace it
                    while (not self._order and not self._closing) or self._ready:
                        self._cv.wait()
                    if not self._order:
                        return
                    topic = self._order.popleft()
                    item = self._queues[topic].popleft()
                if self._prepare is None:
                    self._send_counted(topic, item)
                    continue
                try:
                    prepared = self._prepare(topic, item)
                except Exception as e:  # e.g. a message that does not serialise: counted like a failed put
                    self.failed[topic] += 1
                    log.warning("bus: encoding %s failed: %s: %s", topic, type(e).__name__, e)
                    continue
                with self._cv:
                    self._ready.append((topic, prepared))
                    self._cv.notify_all()
        finally:
            with self._cv:
                self._preparing_done = True
                self._cv.notify_all()

    def _run_sender(self) -> None:
        while True:
            with self._cv:
                while not self._ready and not self._preparing_done:
                    self._cv.wait()
                if not self._ready:
                    return
                topic, prepared = self._ready.popleft()
                self._cv.notify_all()  # the queue's thread may prepare the next item now
            self._send_counted(topic, prepared)

    def close(self, timeout_s: float) -> None:
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        deadline = time.monotonic() + timeout_s
        for t in (self._thread, self._sender):
            if t is None:
                continue
            t.join(max(deadline - time.monotonic(), 0.0))
            if t.is_alive():
                log.error("bus: %s did not drain within %.1f s", t.name, timeout_s)


def payload_encoding(schema: str) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema)


class Bus:
    """The daemon's side of the bus. Thread-safe ``publish``; everything else from the event loop.

    ``Bus(station, zenoh_config)`` then ``await start()``; ``serve_commands(handler)`` to accept
    commands; ``await close()``. ``zenoh_config`` is a ``zenoh.Config`` or a ``BusConfig``.
    """

    def __init__(self, station: str, zenoh_config: zenoh.Config | BusConfig, *, frame_queue_depth: int | None = None,
                 state_queue_depth: int | None = None, command_timeout_s: float | None = None,
                 max_command_bytes: int | None = None) -> None:
        self.station = check_station(station)
        bc = zenoh_config if isinstance(zenoh_config, BusConfig) else None
        if bc is not None and bc.station != station:
            raise ConfigError(f"bus: station {station!r} differs from bus.station {bc.station!r} (the ACL and "
                              "keys must agree)")
        self._zconfig = make_zenoh_config(bc) if bc else zenoh_config
        # before start() creates the frame thread and zenoh's threads, so they share the main arena
        keep_freed_memory(bc.malloc_keep_bytes if bc else BusConfig.model_fields["malloc_keep_bytes"].default)
        self.frame_queue_depth = frame_queue_depth or (bc.frame_queue_depth if bc else 2)
        self.state_queue_depth = state_queue_depth or (bc.state_queue_depth if bc else 1024)
        self.command_timeout_s = command_timeout_s or (bc.command_timeout_s if bc else 10.0)
        self.max_command_bytes = max_command_bytes or (bc.max_command_bytes if bc else DEFAULT_MAX_COMMAND_BYTES)
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._frames: _Outbox | None = None
        self._state: _Outbox | None = None
        self._token = None
        self._queryables: list[Any] = []
        self._handler: CommandHandler | None = None
        self._command_tasks: set[asyncio.Task] = set()
        self._reply_lock = threading.Lock()
        self._reply_thread: _Outbox | None = None
        self._last_status: bytes | None = None
        self._closed = False
        self.commands_received: Counter[str] = Counter()
        self.commands_rejected: Counter[str] = Counter()

    @classmethod
    def from_config(cls, cfg: BusConfig) -> "Bus":
        return cls(cfg.station, cfg)

    # lifecycle ----------------------------------------------------------------------------
    async def start(self, timeout_s: float = 10.0) -> None:
        if self._session is not None:
            raise BusError("bus already started")
        init_zenoh_logging()
        self._loop = asyncio.get_running_loop()
        try:
            self._session = await asyncio.wait_for(asyncio.to_thread(zenoh.open, self._zconfig), timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise BusTimeout(f"zenoh session did not open within {timeout_s:.3g} s") from e
        except Exception as e:
            raise BusError(f"cannot open zenoh session: {e}") from e
        s = self._session
        for name, spec in TOPICS.items():
            key = topic_key(self.station, name)
            if spec.kind == "frame":
                pub = s.declare_publisher(key, encoding=payload_encoding(spec.schema),
                                          congestion_control=zenoh.CongestionControl.DROP,
                                          priority=zenoh.Priority.DATA_LOW)
            else:
                pub = s.declare_publisher(key, encoding=payload_encoding(spec.schema),
                                          congestion_control=zenoh.CongestionControl.BLOCK,
                                          priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
            self._publishers[name] = pub
        self._frames = _Outbox("frames", {t: self.frame_queue_depth for t, sp in TOPICS.items() if sp.kind == "frame"},
                               self._put_encoded, prepare=self._encode)
        self._state = _Outbox("state", {t: self.state_queue_depth for t, sp in TOPICS.items() if sp.kind == "state"},
                              self._put)
        self._reply_thread = _Outbox("replies", {"reply": 10_000}, self._send_reply)
        self._queryables.append(s.declare_queryable(topic_key(self.station, "status"), self._on_status_query))
        self._token = s.liveliness().declare_token(alive_key(self.station))

    async def close(self, timeout_s: float = 5.0) -> None:
        """Drain queued messages (up to ``timeout_s``), answer pending commands, drop the liveliness token."""
        if self._closed:
            return
        self._closed = True
        for t in list(self._command_tasks):
            t.cancel()
        if self._command_tasks:
            await asyncio.gather(*self._command_tasks, return_exceptions=True)
        if self._session is None:
            return
        def _step(what: str, fn) -> None:
            # one failing undeclare must not leave the worker threads running (the process
            # would then never exit) or the session open
            try:
                fn()
            except Exception as e:  # zenoh raises ZError
                log.warning("bus close: %s failed: %s", what, e)

        for q in self._queryables:
            _step("undeclare queryable", q.undeclare)
        self._queryables.clear()

        def _shutdown() -> None:
            for box in (self._state, self._frames, self._reply_thread):
                if box is not None:
                    _step("drain outbox", lambda b=box: b.close(timeout_s))
            if self._token is not None:
                _step("undeclare liveliness token", self._token.undeclare)
            for pub in self._publishers.values():
                _step("undeclare publisher", pub.undeclare)
            _step("close session", self._session.close)

        await asyncio.to_thread(_shutdown)

    async def __aenter__(self) -> "Bus":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # publishing ---------------------------------------------------------------------------
    def publish(self, topic: str, msg: Message) -> bool:
        """Queue ``msg`` for ``topic``; never blocks. Returns False if an older queued message of
        the same topic was dropped to make room (counted in ``stats()``).

        The message is serialised later on a worker thread: do not modify it after publishing.
        """
        spec = TOPICS.get(topic)
        if spec is None:
            raise BusError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})")
        if not isinstance(msg, Message) or msg.DESCRIPTOR.full_name != spec.schema:
            got = msg.DESCRIPTOR.full_name if isinstance(msg, Message) else type(msg).__name__
            raise BusError(f"topic {topic!r} carries {spec.schema}, got {got}")
        if self._frames is None or self._state is None or self._closed:
            raise BusError("bus is not started (or already closed)")
        if topic == "status":
            # the status queryable answers with the newest status from the moment it is published,
            # not once the state thread got to it (a few hundred bytes)
            self._last_status = msg.SerializeToString()
        return (self._frames if spec.kind == "frame" else self._state).put(topic, msg)

    def _put(self, topic: str, msg: Message) -> int:
        data = msg.SerializeToString()
        self._publishers[topic].put(data)
        return len(data)

    @staticmethod
    def _encode(_topic: str, msg: Message) -> tuple[zenoh.ZBytes, int]:
        # serialise and copy into zenoh's buffer here (both hold the GIL), so that the put
        # thread only waits for the link; the serialised bytes are freed at once
        data = msg.SerializeToString()
        return zenoh.ZBytes(data), len(data)

    def _put_encoded(self, topic: str, item: tuple[zenoh.ZBytes, int]) -> int:
        payload, n = item
        self._publishers[topic].put(payload)
        return n

    def stats(self) -> dict[str, dict[str, int]]:
        """Per topic: ``published`` (publish() calls), ``sent`` (puts done), ``dropped`` (ring
        overflow), ``failed`` puts and ``bytes`` sent."""
        out: dict[str, dict[str, int]] = {}
        for box in (self._frames, self._state):
            if box is None:
                continue
            for t in box._queues:
                out[t] = {"published": box.published[t], "sent": box.sent[t], "dropped": box.dropped[t],
                          "failed": box.failed[t], "bytes": box.bytes[t]}
        return out

    def pending(self) -> int:
        return sum(b.pending() for b in (self._frames, self._state) if b is not None)

    # status queryable ---------------------------------------------------------------------
    def _on_status_query(self, query: zenoh.Query) -> None:
        data = self._last_status
        try:
            if data is None:
                query.reply_err(json.dumps({"ok": False, "error": {"kind": "unavailable",
                                                                   "message": "no status published yet"}}),
                                encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                # a reply inherits the query's priority and congestion control (zenoh 1.x)
                query.reply(query.key_expr, data, encoding=payload_encoding("woundscan.Status"))
        finally:
            query.drop()

    # commands -----------------------------------------------------------------------------
    def serve_commands(self, handler: CommandHandler) -> None:
        """Answer ``cmd/start``, ``cmd/abort``, ``cmd/ack_fault`` with ``await handler(name, command)``.

        ``command`` is the validated pydantic model (``StartCommand`` …). The handler returns a
        JSON-able dict / model (sent back as ``result``) or raises ``CommandError`` (sent back as a
        ``rejected`` error reply). It must finish within ``command_timeout_s``.
        """
        if self._session is None or self._closed:
            raise BusError("bus is not started (or already closed)")
        if self._handler is not None:
            raise BusError("commands are already being served")
        self._handler = handler
        for name in COMMANDS:
            self._queryables.append(self._session.declare_queryable(
                command_key(self.station, name), lambda q, n=name: self._on_command(n, q)))

    def _on_command(self, name: str, query: zenoh.Query) -> None:
        # zenoh thread: validate here so a malformed command is answered without touching the loop
        self.commands_received[name] += 1
        try:
            # the length first, from zenoh's buffer: an oversized payload is never copied or parsed
            check_command_size(name, len(query.payload) if query.payload is not None else 0, self.max_command_bytes)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            cmd = parse_command(name, payload, max_bytes=self.max_command_bytes)
        except CommandPayloadError as e:
            self.commands_rejected[name] += 1
            self._queue_reply(query, name, None, _error("invalid_request", str(e), e.field))
            return
        try:
            assert self._loop is not None
            self._loop.call_soon_threadsafe(self._dispatch, query, name, cmd)
        except RuntimeError:  # loop closed: the daemon is going away
            self._queue_reply(query, name, getattr(cmd, "request_id", None),
                              _error("shutting_down", "station is shutting down"))

    def _dispatch(self, query: zenoh.Query, name: str, cmd: BaseModel) -> None:
        if self._closed:
            self._queue_reply(query, name, getattr(cmd, "request_id", None),
                              _error("shutting_down", "station is shutting down"))
            return
        task = asyncio.create_task(self._run_command(query, name, cmd), name=f"bus-cmd-{name}")
        self._command_tasks.add(task)
        task.add_done_callback(self._command_tasks.discard)

    async def _run_command(self, query: zenoh.Query, name: str, cmd: BaseModel) -> None:
        rid = getattr(cmd, "request_id", None)
        try:
            assert self._handler is not None
            result = await asyncio.wait_for(self._handler(name, cmd), self.command_timeout_s)
        except asyncio.CancelledError:
            self._queue_reply(query, name, rid, _error("shutting_down", "station is shutting down"))
            raise
        except (asyncio.TimeoutError, TimeoutError):
            self.commands_rejected[name] += 1
            self._queue_reply(query, name, rid, _error("timeout", f"handler did not finish within "
                                                                  f"{self.command_timeout_s:.3g} s"))
            return
        except WoundscanError as e:
            self.commands_rejected[name] += 1
            self._queue_reply(query, name, rid, _error("rejected", str(e)))
            return
        except Exception as e:  # a handler bug must still answer the operator, and be logged
            log.exception("bus: handler for cmd/%s failed", name)
            self.commands_rejected[name] += 1
            self._queue_reply(query, name, rid, _error("internal", f"{type(e).__name__}: {e}"))
            return
        if isinstance(result, BaseModel):
            result = result.model_dump(mode="json")
        self._queue_reply(query, name, rid, None, result if result is not None else {})

    def _queue_reply(self, query: zenoh.Query, name: str, request_id: str | None, error: dict | None,
                     result: Any = None) -> None:
        body: dict[str, Any] = {"ok": error is None, "command": name, "request_id": request_id}
        if error is None:
            body["result"] = result
        else:
            body["error"] = error
        try:
            data = json.dumps(body).encode()
        except (TypeError, ValueError) as e:
            log.error("bus: cmd/%s result is not JSON-serialisable: %s", name, e)
            body = {"ok": False, "command": name, "request_id": request_id,
                    "error": _error("internal", f"result is not JSON-serialisable: {e}")}
            data = json.dumps(body).encode()
        assert self._reply_thread is not None
        try:
            self._reply_thread.put("reply", (query, error is None, data))
        except BusError:
            query.drop()

    def _send_reply(self, _topic: str, item: tuple[zenoh.Query, bool, bytes]) -> int:
        query, ok, data = item
        try:
            if ok:
                query.reply(query.key_expr, data, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err(data, encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            query.drop()  # finalises the query: the caller's get() completes now
        return len(data)


def _error(kind: str, message: str, field: str | None = None) -> dict[str, Any]:
    return {"kind": kind, "message": message, "field": field}


class BusLogHandler(logging.Handler):
    """A logging handler that publishes records as ``foxglove.Log`` on the bus's ``log`` topic."""

    def __init__(self, bus: Bus, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.bus = bus

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.bus.publish("log", schemas.log_record_to_log(record))
        except Exception:  # logging must never raise into the caller
            self.handleError(record)


# --- the subscriber side --------------------------------------------------------------------

class Subscription:
    """Decoded messages of one topic, newest-first semantics: at most ``capacity`` are buffered.

    Reading happens on a reader thread from a zenoh ``RingChannel``; with a ``callback`` that
    thread calls it (slow callbacks only cause older frames to be dropped), otherwise messages go
    to the event loop for ``await recv()`` / ``async for``.
    """

    def __init__(self, client: "BusClient", topic: str, capacity: int,
                 callback: Callable[[Message], None] | None) -> None:
        self.topic = topic
        self.spec = TOPICS[topic]
        self.key = topic_key(client.station, topic)
        self.capacity = capacity
        self.received = 0
        self.decode_errors = 0
        self.dropped_local = 0
        self._callback = callback
        self._loop = client._loop
        self._buf: deque[Message] = deque()
        self._waiter: asyncio.Future | None = None
        assert client._session is not None
        self._sub = client._session.declare_subscriber(self.key, zenoh.handlers.RingChannel(capacity))
        self._handler = self._sub.handler  # recv() on the handler, so undeclare() can end it
        self._closed = False
        self._thread = threading.Thread(target=self._read, name=f"woundscan-bus-sub-{topic}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            try:
                sample = self._handler.recv()
            except Exception:  # ZError: channel closed by undeclare()
                return
            try:
                msg = schemas.decode(self.spec.schema, sample.payload.to_bytes())
            except schemas.PayloadError as e:
                self.decode_errors += 1
                log.warning("bus: %s: %s", self.key, e)
                continue
            self.received += 1
            if self._callback is not None:
                try:
                    self._callback(msg)
                except Exception:
                    log.exception("bus: subscriber callback for %s failed", self.key)
            else:
                try:
                    self._loop.call_soon_threadsafe(self._deliver, msg)
                except RuntimeError:  # loop closed
                    return

    def _deliver(self, msg: Message) -> None:
        if len(self._buf) >= self.capacity:
            self._buf.popleft()
            self.dropped_local += 1
        self._buf.append(msg)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def recv(self, timeout_s: float | None = 5.0) -> Message:
        """The oldest buffered message (of at most ``capacity`` newest), waiting up to ``timeout_s``."""
        if self._callback is not None:
            raise BusError(f"subscription to {self.topic} delivers to its callback, not recv()")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._buf:
            if self._closed:
                raise BusError(f"subscription to {self.topic} is closed")
            self._waiter = self._loop.create_future()
            try:
                remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
                await asyncio.wait_for(self._waiter, remaining)
            except (asyncio.TimeoutError, TimeoutError):
                raise BusTimeout(f"no message on {self.key} within {timeout_s:.3g} s") from None
            finally:
                self._waiter = None
        return self._buf.popleft()

    def __aiter__(self):
        return self

    async def __anext__(self) -> Message:
        try:
            return await self.recv(None)
        except BusError:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Undeclare and join the reader thread (blocking, short)."""
        if self._closed:
            return
        self._closed = True
        self._sub.undeclare()
        self._thread.join(5.0)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)


class AliveWatch:
    """Tracks ``woundscan/<station>/alive`` through a liveliness subscriber (history included)."""

    def __init__(self, client: "BusClient") -> None:
        self.alive = False
        self.changes = 0
        self._loop = client._loop
        self._changed = asyncio.Event()
        assert client._session is not None
        self._sub = client._session.liveliness().declare_subscriber(alive_key(client.station), self._on_sample,
                                                                    history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        try:
            self._loop.call_soon_threadsafe(self._set, alive)
        except RuntimeError:  # loop closed
            pass

    def _set(self, alive: bool) -> None:
        self.alive = alive
        self.changes += 1
        self._changed.set()

    async def wait(self, alive: bool, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.alive != alive:
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), max(deadline - time.monotonic(), 0.0))
            except (asyncio.TimeoutError, TimeoutError):
                raise BusTimeout(f"station did not become {'alive' if alive else 'gone'} within "
                                 f"{timeout_s:.3g} s") from None

    def close(self) -> None:
        self._sub.undeclare()


def _zenoh_own_error(reply: zenoh.Reply) -> bool:
    """An error reply zenoh made itself, not a woundscan queryable (whose replies are always JSON):
    a query nobody answered in time gets one ("Timeout") — seen for a query the router's ACL denied.
    It means no answer, as an empty reply list does."""
    if reply.err is None:
        return False
    try:
        json.loads(reply.err.payload.to_bytes())
    except ValueError:
        return True
    return False


class BusClient:
    """Monitor / test side: subscribe to telemetry, send commands, query status and liveliness."""

    def __init__(self, station: str, zenoh_config: zenoh.Config | BusConfig) -> None:
        self.station = check_station(station)
        self._zconfig = make_zenoh_config(zenoh_config) if isinstance(zenoh_config, BusConfig) else zenoh_config
        # a monitor decodes every frame: the same fresh-page cost as on the publishing side
        keep_freed_memory(zenoh_config.malloc_keep_bytes if isinstance(zenoh_config, BusConfig)
                          else BusConfig.model_fields["malloc_keep_bytes"].default)
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs: list[Subscription] = []
        self._watches: list[AliveWatch] = []

    async def start(self, timeout_s: float = 10.0) -> None:
        init_zenoh_logging()
        self._loop = asyncio.get_running_loop()
        try:
            self._session = await asyncio.wait_for(asyncio.to_thread(zenoh.open, self._zconfig), timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise BusTimeout(f"zenoh session did not open within {timeout_s:.3g} s") from e
        except Exception as e:
            raise BusError(f"cannot open zenoh session: {e}") from e

    async def close(self) -> None:
        for w in self._watches:
            w.close()
        self._watches.clear()
        subs, self._subs = self._subs, []
        if self._session is None:
            return
        session, self._session = self._session, None

        def _shutdown() -> None:
            for s in subs:
                s.close()
            session.close()

        await asyncio.to_thread(_shutdown)

    async def __aenter__(self) -> "BusClient":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def _require(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("client is not started")
        return self._session

    def subscribe(self, topic: str, *, capacity: int | None = None,
                  callback: Callable[[Message], None] | None = None) -> Subscription:
        """Subscribe to a telemetry topic. ``capacity`` defaults to 2 for frame topics, 256 for state."""
        self._require()
        if topic not in TOPICS:
            raise BusError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})")
        cap = capacity or (2 if TOPICS[topic].kind == "frame" else 256)
        sub = Subscription(self, topic, cap, callback)
        self._subs.append(sub)
        return sub

    def watch_alive(self) -> AliveWatch:
        self._require()
        w = AliveWatch(self)
        self._watches.append(w)
        return w

    async def _get(self, key: str, payload: bytes | None, timeout_s: float) -> list[zenoh.Reply]:
        """Query ``key``. An empty answer means no queryable matched (e.g. routes not settled just
        after connecting), so the query was not delivered and is retried until ``timeout_s``;
        every woundscan queryable always replies, so a delivered query never comes back empty."""
        session = self._require()
        deadline = time.monotonic() + timeout_s

        def _query(t: float) -> list[zenoh.Reply]:
            replies = session.get(key, payload=payload, timeout=t, congestion_control=zenoh.CongestionControl.BLOCK,
                                  priority=zenoh.Priority.REAL_TIME, express=True)
            return [r for r in replies if not _zenoh_own_error(r)]

        while True:
            replies = await asyncio.to_thread(_query, max(deadline - time.monotonic(), 0.05))
            if replies or deadline - time.monotonic() <= 0.05:
                return replies
            await asyncio.sleep(0.05)

    async def command_raw(self, name: str, payload: bytes, *, timeout_s: float = 15.0) -> dict[str, Any]:
        """Send raw payload bytes to ``cmd/<name>``; returns the decoded reply (``ok`` true or false)."""
        key = command_key(self.station, name)
        replies = await self._get(key, payload, timeout_s)
        if not replies:
            raise BusTimeout(f"no answer to cmd/{name} from station {self.station!r} within {timeout_s:.3g} s")
        r = replies[0]
        body = r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes()
        try:
            reply = json.loads(body)
        except json.JSONDecodeError as e:
            raise BusError(f"cmd/{name}: station sent a reply that is not JSON: {e}") from e
        if r.ok is None and reply.get("ok", False):
            raise BusError(f"cmd/{name}: error reply claims ok")
        return reply

    async def command(self, name: str, payload: dict[str, Any] | None = None, *, timeout_s: float = 15.0) -> Any:
        """Send a command; returns its ``result`` or raises ``CommandRejected`` / ``BusTimeout``."""
        reply = await self.command_raw(name, json.dumps(payload or {}).encode(), timeout_s=timeout_s)
        if not reply.get("ok"):
            raise CommandRejected(name, reply)
        return reply.get("result")

    async def get_status(self, *, timeout_s: float = 5.0) -> schemas.Status:
        key = topic_key(self.station, "status")
        replies = await self._get(key, None, timeout_s)
        if not replies:
            raise BusTimeout(f"no status from station {self.station!r} within {timeout_s:.3g} s")
        r = replies[0]
        if r.ok is None:
            raise BusError(f"status query failed: {r.err.payload.to_string()}")
        return schemas.decode("woundscan.Status", r.ok.payload.to_bytes())

    async def is_alive(self, *, timeout_s: float = 2.0) -> bool:
        """Whether the station's liveliness token exists. A query sent just after connecting can
        come back empty at once (routes not settled yet), so an empty answer is retried until
        ``timeout_s``: a station that is gone takes the full timeout to report False."""
        session = self._require()
        key = alive_key(self.station)
        deadline = time.monotonic() + timeout_s

        def _query(t: float) -> bool:
            return any(r.ok is not None for r in session.liveliness().get(key, timeout=t))

        while True:
            remaining = deadline - time.monotonic()
            if await asyncio.to_thread(_query, max(remaining, 0.05)):
                return True
            if deadline - time.monotonic() <= 0.05:
                return False
            await asyncio.sleep(0.05)
