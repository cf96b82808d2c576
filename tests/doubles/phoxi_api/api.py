"""``PhoXiControl`` double (phoxi-api 1.1): library lookup, discovery list, connect with retry."""

from __future__ import annotations

import os
import time

from . import _fake
from ._phoxi_device import PhoXiDevice
from .exceptions import PhoXiError, PhoXiErrorResponse, PhoXiTimeoutError

INFINITE_TIMEOUT = 365 * 24 * 60 * 60 * 1000


class PhoXiControl:
    def __init__(self, api_lib_path: str | None = None):
        if api_lib_path is None:
            root = os.getenv("PHOXI_CONTROL_PATH")
            if not root:
                raise PhoXiError("PHOXI_CONTROL_PATH environment variable is not set")
            api_lib_path = os.path.join(root, "API/lib/libPhoXi_API.so")
        if not os.path.isfile(api_lib_path):
            raise PhoXiError(f"Library not found at {api_lib_path}")
        self._app = _fake.APP

    def is_phoxicontrol_running(self) -> bool:
        return self._app.running

    def get_device_list(self, refresh: bool = False) -> list[dict]:
        return self._app.device_list()

    def can_connect(self, device_id) -> bool:
        for d in self.get_device_list():
            if d["id"] == device_id:
                return d["ready"]
        return False

    def create(self, device_id: str) -> PhoXiDevice:
        if not device_id:
            raise PhoXiError("Device ID is required")
        return PhoXiDevice(device_id=device_id, api=self._app)

    def connect(self, device_id: str, address: str | None = None, timeout_ms: int = INFINITE_TIMEOUT) -> PhoXiDevice:
        if not device_id:
            raise PhoXiError("Device ID is required")
        start = time.time()
        device = PhoXiDevice(device_id=device_id, api=self._app)
        while True:
            try:
                device.connect(address=address)
                return device
            except PhoXiErrorResponse as e:
                if time.time() * 1000 >= start * 1000 + timeout_ms:
                    raise PhoXiTimeoutError(f"Failed to connect to device, exception: {e}") from None
                time.sleep(0.05)  # the real wrapper waits 0.5 s between attempts
