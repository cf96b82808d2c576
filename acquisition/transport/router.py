"""The site router (``woundscan router --config site.toml``): the one Zenoh router of a site that
every daemon, operator console and monitor connects to as a *client*.

Why a router: zenoh enforces access control on the links of the instance that has it configured.
Clients in client mode route everything through their router, so one router with mutual TLS and
a default-deny ACL decides who may do what, by certificate common name (``woundscan.acquisition.transport.pki``).
Scouting is off (multicast and gossip): peers that scout could find each other and bypass it.

Roles (see ``docs/keyspace.md`` for the full table):

* **station** ``station-<name>``: publishes its telemetry under ``woundscan/<name>/…``, declares
  its status and command queryables and its liveliness token. Nothing of another station.
* **operator** ``operator-<name>``: sends commands (queries on ``cmd/*``) to *its* stations, reads
  their status queryable, liveliness and state telemetry (no patient images).
* **monitor** ``monitor-<name>``: subscribes to telemetry of its stations and reads their status
  and liveliness; the patient-data topics (``bus.PATIENT_DATA_TOPICS``: colour image, scanner
  cloud, fused model) only with ``images = true``. Never a command.

Anything else is denied, including any message from a certificate whose common name is not in
the site file (the CA signed it, but it has no role): such a client connects and then gets nothing.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import Field, field_validator, model_validator

from woundscan.acquisition.transport.bus import (
    COMMANDS, KEY_ROOT, PATIENT_DATA_TOPICS, STATION_PATTERN, TOPICS, BusConfig, BusTlsConfig, ENDPOINT_RE,
    frame_link_settings,
)
from woundscan.core.config import StrictModel, load_toml
from woundscan.acquisition.transport.pki import NAME_PATTERN, common_name
from woundscan.core.errors import ConfigError, WoundscanError

log = logging.getLogger(__name__)

ALL = "*"
# zenoh's own logger for ACL decisions: denials are logged at debug level there
ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"


class RouterSection(StrictModel):
    """``[router]``: the router's own endpoints and certificate."""

    name: str = Field("site", pattern=NAME_PATTERN, description="router name; its certificate is router-<name>")
    listen: list[str] = Field(default_factory=lambda: ["tls/localhost:7447"],
                              description="endpoints to listen on; tls/ or quic/ only (mutual TLS)")
    tls: BusTlsConfig = Field(description="site CA, the router's certificate and key")
    log_denials: bool = Field(False, description="log the ACL's decisions (zenoh's trace log of the ACL, one per "
                                                 "routed message): the first per subject, message kind and key "
                                                 "in full, then a count of the repeats every "
                                                 "denial_summary_interval_s")
    denial_summary_interval_s: float = Field(60.0, ge=1.0, le=86400.0,
                                             description="with log_denials: how often repeated decisions are counted "
                                                         "in one line each")
    # The router relays every frame from a station to its monitors over its own links: the same
    # transport settings as the daemons' sessions (same defaults, limits and reasons as BusConfig's),
    # or a frame that left the station quickly queues behind zenoh's defaults at the router.
    frame_send_timeout_s: float = BusConfig.model_fields["frame_send_timeout_s"]
    frame_tx_queue_batches: int = BusConfig.model_fields["frame_tx_queue_batches"]
    link_send_buffer_bytes: int = BusConfig.model_fields["link_send_buffer_bytes"]

    @field_validator("listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one endpoint is needed")
        for ep in v:
            if not ENDPOINT_RE.match(ep):
                raise ValueError(f"{ep!r} is not a zenoh endpoint like tls/localhost:7447")
            if not ep.startswith(("tls/", "quic/")):
                raise ValueError(f"{ep!r}: the site router listens on tls/ or quic/ only (a plain endpoint would "
                                 "bypass authentication)")
        return v


class StationEntry(StrictModel):
    name: str = Field(pattern=STATION_PATTERN, description="station name (its keys are woundscan/<name>/...)")
    common_name: str | None = Field(None, min_length=1, max_length=64,
                                    description="certificate common name; default station-<name>")

    def cn(self) -> str:
        return self.common_name or common_name("station", self.name)


class OperatorEntry(StrictModel):
    name: str = Field(pattern=NAME_PATTERN)
    common_name: str | None = Field(None, min_length=1, max_length=64, description="default operator-<name>")
    stations: list[str] = Field(default_factory=lambda: [ALL], description="stations it may command; '*' = all")

    def cn(self) -> str:
        return self.common_name or common_name("operator", self.name)


class MonitorEntry(StrictModel):
    name: str = Field(pattern=NAME_PATTERN)
    common_name: str | None = Field(None, min_length=1, max_length=64, description="default monitor-<name>")
    stations: list[str] = Field(default_factory=lambda: [ALL], description="stations it may watch; '*' = all")
    images: bool = Field(False, description="may receive the patient-data topics (colour image, clouds, model)")

    def cn(self) -> str:
        return self.common_name or common_name("monitor", self.name)


class SiteConfig(StrictModel):
    """``site.toml``: the router and every endpoint's role. See ``site.example.toml``."""

    router: RouterSection
    stations: list[StationEntry] = Field(default_factory=list)
    operators: list[OperatorEntry] = Field(default_factory=list)
    monitors: list[MonitorEntry] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> "SiteConfig":
        names = [s.name for s in self.stations]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"stations listed twice: {sorted(dup)}")
        cns = [e.cn() for e in (*self.stations, *self.operators, *self.monitors)] + [common_name("router",
                                                                                                  self.router.name)]
        dup = {c for c in cns if cns.count(c) > 1}
        if dup:
            raise ValueError(f"certificate common names used by two entries: {sorted(dup)}")
        for kind, entries in (("operators", self.operators), ("monitors", self.monitors)):
            for e in entries:
                if ALL in e.stations and len(e.stations) > 1:
                    raise ValueError(f"{kind} {e.name}: stations is either ['*'] or a list of names")
                unknown = [s for s in e.stations if s != ALL and s not in names]
                if unknown:
                    raise ValueError(f"{kind} {e.name}: unknown stations {unknown} (site stations: {names})")
        return self


def load_site(path: str | Path) -> SiteConfig:
    """Load and validate ``site.toml``; relative certificate paths are taken from the file's folder."""
    path = Path(path)
    site = load_toml(SiteConfig, path)
    base = path.resolve().parent
    tls = site.router.tls
    resolved = {k: str((base / getattr(tls, k)).resolve()) if not Path(getattr(tls, k)).is_absolute()
                else getattr(tls, k) for k in ("ca_certificate", "certificate", "private_key")}
    for k, f in resolved.items():
        if not Path(f).is_file():
            raise ConfigError(f"{path}: router.tls.{k} = {f!r}: file does not exist")
    return site.model_copy(update={"router": site.router.model_copy(update={"tls": tls.model_copy(update=resolved)})})


# --- the ACL -------------------------------------------------------------------------------

def _keys(stations: list[str], suffixes: list[str]) -> list[str]:
    # '*' is one key chunk: woundscan/*/status matches every station's status and nothing deeper
    return [f"{KEY_ROOT}/{s}/{suf}" for s in stations for suf in suffixes]


def _targets(entry_stations: list[str]) -> list[str]:
    return [ALL] if ALL in entry_stations else list(entry_stations)


def site_acl(site: SiteConfig) -> dict[str, Any]:
    """The router's ``access_control`` block: default deny; one subject per certificate common
    name; each role gets exactly the messages above, on exact keys (or ``woundscan/*/…`` for
    "all stations", so a monitor can discover stations with one wildcard liveliness subscriber).

    Flows: *ingress* is what the router accepts from that client, *egress* what it forwards to it.
    A put from station A reaches monitor M only if A's ingress put and M's egress put both allow it.
    """
    telemetry = list(TOPICS)
    state = [t for t, spec in TOPICS.items() if spec.kind == "state"]
    no_patient_data = [t for t in telemetry if t not in PATIENT_DATA_TOPICS]
    cmd = [f"cmd/{n}" for n in COMMANDS]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: Literal["ingress", "egress"], messages: list[str], keys: list[str]) -> str:
        rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys})
        return rid

    def grant(sid: str, cn: str, rule_ids: list[str]) -> None:
        subjects.append({"id": sid, "cert_common_names": [cn]})
        policies.append({"id": f"{sid}-policy", "rules": rule_ids, "subjects": [sid]})

    for st in site.stations:
        s = [st.name]
        p = f"station-{st.name}"
        grant(p, st.cn(), [
            rule(f"{p}-publish", "ingress", ["put", "delete"], _keys(s, [TOPICS[t].suffix for t in telemetry])),
            # the router answers the client's interest with matching subscribers (publisher
            # matching / write-side filtering): without it the station might never send
            rule(f"{p}-matching", "egress", ["declare_subscriber"], _keys(s, [TOPICS[t].suffix for t in telemetry])),
            rule(f"{p}-queryables", "ingress", ["declare_queryable", "reply"], _keys(s, ["status", *cmd])),
            rule(f"{p}-queries", "egress", ["query"], _keys(s, ["status", *cmd])),
            rule(f"{p}-alive", "ingress", ["liveliness_token"], _keys(s, ["alive"])),
        ])
    for op in site.operators:
        s = _targets(op.stations)
        p = f"operator-{op.name}"
        grant(p, op.cn(), [
            rule(f"{p}-commands", "ingress", ["query"], _keys(s, ["status", *cmd])),
            rule(f"{p}-replies", "egress", ["reply", "declare_queryable"], _keys(s, ["status", *cmd])),
            rule(f"{p}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query", "declare_subscriber"],
                 _keys(s, ["alive", *[TOPICS[t].suffix for t in state]])),
            rule(f"{p}-watch-out", "egress", ["liveliness_token", "put", "delete"],
                 _keys(s, ["alive", *[TOPICS[t].suffix for t in state]])),
        ])
    for mon in site.monitors:
        s = _targets(mon.stations)
        p = f"monitor-{mon.name}"
        topics = [TOPICS[t].suffix for t in (telemetry if mon.images else no_patient_data)]
        grant(p, mon.cn(), [
            rule(f"{p}-subscribe", "ingress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                 _keys(s, topics + ["alive"])),
            rule(f"{p}-receive", "egress", ["put", "delete", "liveliness_token"], _keys(s, topics + ["alive"])),
            rule(f"{p}-status", "ingress", ["query"], _keys(s, ["status"])),
            rule(f"{p}-status-out", "egress", ["reply", "declare_queryable"], _keys(s, ["status"])),
        ])
    if not policies:
        raise ConfigError("site: no stations, operators or monitors: the router would deny everything")
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_zenoh_settings(site: SiteConfig) -> dict[str, Any]:
    tls = site.router.tls
    return {
        "mode": "router",
        "listen/endpoints": list(site.router.listen),
        "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "transport/shared_memory/enabled": False,
        "transport/link/tls/root_ca_certificate": tls.ca_certificate,
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/listen_certificate": tls.certificate,
        "transport/link/tls/listen_private_key": tls.private_key,
        **frame_link_settings(site.router.frame_send_timeout_s, site.router.frame_tx_queue_batches,
                              site.router.link_send_buffer_bytes),
        # the router never dials out; the admin space would answer `@/…` queries about the site
        "adminspace/enabled": False,
        "access_control": site_acl(site),
    }


def make_router_config(site: SiteConfig) -> zenoh.Config:
    c = zenoh.Config()
    for key, value in router_zenoh_settings(site).items():
        try:
            c.insert_json5(key, json.dumps(value))
        except Exception as e:  # zenoh's ZError; name the setting
            raise ConfigError(f"router: cannot set zenoh {key} = {value!r}: {e}") from e
    return c


class Router:
    """A zenoh session in router mode (``async with Router(site): ...``)."""

    def __init__(self, site: SiteConfig) -> None:
        self.site = site
        self._zconfig = make_router_config(site)
        self.session: zenoh.Session | None = None

    async def start(self, timeout_s: float = 15.0) -> None:
        try:
            self.session = await asyncio.wait_for(asyncio.to_thread(zenoh.open, self._zconfig), timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise WoundscanError(f"zenoh router did not start within {timeout_s:.3g} s") from e
        except Exception as e:
            raise WoundscanError(f"zenoh router {self.site.router.listen}: cannot start: {e}") from e

    @property
    def zid(self) -> str:
        return str(self.session.info.zid()) if self.session is not None else ""

    async def close(self) -> None:
        if self.session is not None:
            s, self.session = self.session, None
            await asyncio.to_thread(s.close)

    async def __aenter__(self) -> "Router":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


# ACL decision lines of zenoh's trace log (1.x). The first for a session and key names the certificate:
#   "… access_control: <zid> on Interface(lo)+CertCommonName(monitor-desk)+Transport(Tls)+<zid> is
#    unauthorized to Put (ingress) on woundscan/ward3/cmd/start"
# and every later message of that kind repeats it as "… access_control: Using cached result: <zid> is
# unauthorized to Put (ingress) on woundscan/ward3/cmd/start".
_DECISION_RE = re.compile(r"access_control: (?:Using cached result: )?(?P<subject>[0-9a-f]+)\b.*?"
                          r"\bis (?P<verdict>unauthorized|authorized) to (?P<action>.+?) \((?P<flow>\w+)\) on "
                          r"(?P<key>\S+)")
_CN_RE = re.compile(r"CertCommonName\(([^)]*)\)")
_ANSI_RE = re.compile(r"\x1b\[[0-9;]*m")


class DecisionLogFilter:
    """zenoh's ACL trace log has one line per routed message (41k lines in 6 minutes from one
    misconfigured monitor). This passes the first line of each decision (subject, verdict, message
    kind, flow, key) as zenoh wrote it, counts the repeats, and says how many there were at most
    once per ``summary_interval_s`` per decision. Every other line passes unchanged."""

    def __init__(self, summary_interval_s: float = 60.0, clock=time.monotonic) -> None:
        self.summary_interval_s = summary_interval_s
        self._clock = clock
        self._seen: set[tuple[str, ...]] = set()
        self._repeats: dict[tuple[str, ...], int] = {}
        self._names: dict[str, str] = {}  # session id -> certificate common name, from its first line
        self._window_start: float | None = None

    def feed(self, line: str) -> list[str]:
        """The lines to write for one line of zenoh's log (with any summaries now due)."""
        plain = _ANSI_RE.sub("", line)
        m = _DECISION_RE.search(plain)
        out: list[str] = []
        if m is None:
            out.append(line)
        else:
            cn = _CN_RE.search(plain)
            if cn is not None:
                self._names.setdefault(m["subject"], cn.group(1))
            key = (m["subject"], m["verdict"], m["action"], m["flow"], m["key"])
            if key not in self._seen:
                self._seen.add(key)
                out.append(line)
            else:
                self._repeats[key] = self._repeats.get(key, 0) + 1
        return out + self.due()

    def due(self) -> list[str]:
        """Summaries of the repeats, once ``summary_interval_s`` has passed since the last ones."""
        now = self._clock()
        if self._window_start is None:
            self._window_start = now
        if now - self._window_start < self.summary_interval_s:
            return []
        return self.flush()

    def flush(self) -> list[str]:
        """Summaries of every repeat counted so far (at exit, or when due)."""
        now = self._clock()
        elapsed = 0.0 if self._window_start is None else now - self._window_start
        self._window_start = now
        def who(zid: str) -> str:
            return f"CertCommonName({self._names[zid]}) (session {zid})" if zid in self._names else f"session {zid}"

        lines = [f"woundscan router: {who(subject)} {verdict} to {action} ({flow}) on {key}: {n} more time(s) "
                 f"in the last {elapsed:.0f} s (only the first is logged)\n"
                 for (subject, verdict, action, flow, key), n in sorted(self._repeats.items()) if n]
        self._repeats.clear()
        return lines


class _StdoutFilter:
    """Routes fd 1 (where zenoh's Rust logger writes) through a pipe and a ``DecisionLogFilter``
    on a reader thread; this process's own prints keep the real stdout."""

    def __init__(self, summary_interval_s: float) -> None:
        self.filter = DecisionLogFilter(summary_interval_s)
        self._real = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        sys.stdout.flush()
        sys.stdout = open(os.dup(self._real), "w", buffering=1, encoding="utf-8", errors="replace")
        self._out = open(self._real, "w", buffering=1, encoding="utf-8", errors="replace")
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._run, args=(r,), name="router-log-filter", daemon=True)
        self._reader.start()
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="router-log-summary", daemon=True)
        self._ticker.start()

    def _write(self, lines: list[str]) -> None:
        if lines:
            self._out.write("".join(lines))
            self._out.flush()

    def _run(self, fd: int) -> None:
        # never stops reading before EOF: zenoh's threads would block on a full pipe
        with open(fd, "r", encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    with self._lock:
                        self._write(self.filter.feed(line))
                except Exception:  # a bad line must not stop the reader
                    pass

    def _tick(self) -> None:
        # summaries also when zenoh has gone quiet
        while not self._stop.wait(min(5.0, self.filter.summary_interval_s)):
            with self._lock:
                self._write(self.filter.due())

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._write(self.filter.flush())


_stdout_filter: _StdoutFilter | None = None


def init_router_logging(log_denials: bool, summary_interval_s: float = 60.0) -> _StdoutFilter | None:
    """zenoh's tracing log to stdout. Always: a line ``… did not match any configured ACL subject``
    for every connection whose certificate has no role in the site file. With ``log_denials``
    also the ACL's decisions, e.g. ``… CertCommonName(monitor-desk) … is unauthorized to Put
    (ingress) on woundscan/ward3/cmd/start``. zenoh logs one per routed message, so they go
    through ``DecisionLogFilter``: the first of each (subject, verdict, kind, flow, key) in full,
    then a count of the repeats at most every ``summary_interval_s``. ``RUST_LOG`` overrides the
    levels. Returns the filter (``close()`` writes the last counts) when one was installed."""
    global _stdout_filter
    if log_denials and _stdout_filter is None:
        _stdout_filter = _StdoutFilter(summary_interval_s)
    zenoh.init_log_from_env_or(f"warn,{ACL_LOG_TARGET}=trace" if log_denials else f"warn,{ACL_LOG_TARGET}=info")
    return _stdout_filter if log_denials else None


async def serve(site: SiteConfig, ready=None) -> None:
    """Run the router until SIGINT/SIGTERM."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with Router(site) as r:
        if ready is not None:
            ready(r)
        await stop.wait()
