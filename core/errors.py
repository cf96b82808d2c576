"""A short exception hierarchy shared by every driver (python-can style).

Every hardware error names the device and the operation that failed so an engineer at the
bedside can tell *which* box to look at without reading a traceback.
"""

from __future__ import annotations


class WoundscanError(Exception):
    """Base of every error woundscan raises on purpose."""


class ConfigError(WoundscanError):
    """Configuration (file, CLI option, scene file) is invalid. The message names the field."""


class DeviceError(WoundscanError):
    """A device did not do what was asked.

    ``device`` is a human name ("phoxi-sim", "kinova-gen3@192.168.1.10"), ``operation`` the call
    that failed ("connect", "scan", "execute"). Vendor exceptions are chained with ``raise … from``.
    """

    def __init__(self, device: str, operation: str, message: str) -> None:
        self.device = device
        self.operation = operation
        self.detail = message
        super().__init__(f"{device}: {operation}: {message}")


class DeviceTimeout(DeviceError):
    """A device did not answer within its timeout."""


class DeviceDisconnected(DeviceError):
    """The link to the device is down (or was never up)."""


class DeviceBusy(DeviceError):
    """The device is doing something else (e.g. a scan already running, another controller)."""


class BadFrame(DeviceError):
    """The device returned data that cannot be used (wrong shape, corrupt, all invalid)."""


class DeviceNotFound(DeviceDisconnected):
    """The device (or what is needed to reach it: a GenTL producer, PhoXi Control) is not there.

    A subclass of ``DeviceDisconnected`` so code that handles a lost link handles this too; the
    message says what was looked for and what was found instead.
    """
