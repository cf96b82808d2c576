"""One registry of device backends, in python-can's shape (``can/interfaces/__init__.py``).

A backend is named by its kind and its name, the name a config section gives in its ``backend``
field (``[scanner] backend = "gige"``) or the arm server's ``--backend``. The table below holds
``"module:attribute"`` strings, imported only when a backend is asked for, so a station without
the PhoXi SDK never imports it. A site extends the table without editing woundscan through the
entry-point group ``woundscan.backends``: an entry point named ``KIND.NAME`` (``scanner.acme``)
pointing at the factory.
"""

from __future__ import annotations

import importlib
from functools import cache
from importlib import metadata
from typing import Any

from woundscan.core.errors import ConfigError

ENTRY_POINT_GROUP = "woundscan.backends"

# kind → name → "module:factory". Each factory takes the backend's config section (the arm's
# also the file name, time scale and seed); see the kind's make_* function for the call.
BACKENDS: dict[str, dict[str, str]] = {
    "arm": {
        "sim": "woundscan.mocks.arm_sim:create_backend",
        "kortex": "woundscan.drivers.kinova.kortex_backend:create_backend",
    },
    "scanner": {
        "gige": "woundscan.drivers.phoxi.gige:PhoxiGige",
        "phoxi-control": "woundscan.drivers.phoxi.phoxi_control:PhoxiControlScanner",
    },
    "camera": {
        "rtsp": "woundscan.drivers.realsense.rtsp:RtspVisionCamera",
        "usb": "woundscan.drivers.realsense.usb:RealSenseUsbCamera",
    },
    "estop": {
        "serial": "woundscan.safety.estop:EstopReader",
    },
    "detector": {
        "color": "woundscan.acquisition.station.detection:ColorWoundDetector",
        "onnx": "woundscan.acquisition.station.detection:OnnxWoundDetector",
    },
}


class BackendNotFound(ConfigError):
    """No backend of that name, or its module (or a library it needs) cannot be imported."""

    def __init__(self, kind: str, name: str, detail: str) -> None:
        self.kind, self.name = kind, name
        super().__init__(f"{kind} backend {name!r}: {detail}")


@cache
def _entry_points() -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        kind, _, name = ep.name.partition(".")
        if name:
            out.setdefault(kind, {})[name] = ep.value
    return out


def table(kind: str) -> dict[str, str]:
    """name → "module:attribute" for ``kind``: the built-in backends, then the installed entry points."""
    if kind not in BACKENDS:
        raise ConfigError(f"no backend kind {kind!r} (kinds: {', '.join(sorted(BACKENDS))})")
    return {**BACKENDS[kind], **_entry_points().get(kind, {})}


def available(kind: str) -> list[str]:
    return sorted(table(kind))


def load(kind: str, name: str) -> Any:
    """The factory of backend ``name`` of ``kind``, imported now. Raises ``BackendNotFound`` naming
    the backend and, when its import fails, the module that is missing."""
    entries = table(kind)
    if name not in entries:
        raise BackendNotFound(kind, name, f"unknown; choose one of {', '.join(sorted(entries))}")
    module_name, _, attr = entries[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        missing = getattr(e, "name", None) or str(e)
        raise BackendNotFound(kind, name, f"cannot be imported: {missing} is missing ({e})") from e
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BackendNotFound(kind, name, f"{module_name} has no {attr!r}") from None
