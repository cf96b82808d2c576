"""``PhoXiDevice`` double (phoxi-api 1.1): one client session with a unit of the simulated PhoXi Control."""

from __future__ import annotations

from enum import Enum

from .exceptions import PhoXiError, PhoXiErrorResponse

DEFAULT_GET_FRAME_TIMEOUT = 10 * 1000


class PhoXiDevice:
    class TriggerMode(str, Enum):
        SOFTWARE = "Software"
        FREERUN = "Freerun"

    def __init__(self, device_id: str, api) -> None:
        if not device_id:
            raise PhoXiError("Device ID is required")
        self.logout_on_exit = False
        self.stop_acquisition_on_exit = True
        self.strict_values = True
        self._device_id = device_id
        self._app = api
        self._connected = False
        self._device_info: dict = {}

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, exc_type, exc_val, exc_tb):
        try:
            self.disconnect(self.logout_on_exit, self.stop_acquisition_on_exit)
        except PhoXiError:
            if exc_type is not None:
                return
            raise

    def _unit(self):
        return self._app.unit_for_command(self._device_id)

    def info(self) -> dict:
        return self._device_info

    def connect(self, address: str | None = None) -> None:
        if self.is_connected():
            return
        unit = self._app.units.get(self._device_id)
        if unit is None or not unit.listed():
            raise PhoXiErrorResponse("error", f"Device {self._device_id} not found", 1)
        unit.attach(self)
        self._connected = True
        self._device_info = unit.list_entry()

    def disconnect(self, logout: bool = False, stop_acquisition: bool = True) -> None:
        if not self.is_connected():
            self._connected = False
            return
        try:
            self._unit().detach(self, logout=logout, stop_acquisition=stop_acquisition)
        finally:
            self._connected = False

    def is_connected(self) -> bool:
        if not self._connected:
            return False
        unit = self._app.units.get(self._device_id)
        return unit is not None and unit.online and unit.client is self

    def is_acquiring(self) -> bool:
        return self._unit().acquiring

    def start_acquisition(self) -> None:
        if self.is_acquiring():
            return
        self._unit().command("acquisition_start")

    def stop_acquisition(self) -> None:
        if not self.is_acquiring():
            return
        self._unit().command("acquisition_stop")

    def trigger_mode(self) -> "PhoXiDevice.TriggerMode":
        return self.TriggerMode(self._unit().trigger_mode)

    def set_trigger_mode(self, trigger_mode: "PhoXiDevice.TriggerMode") -> None:
        self._unit().command("trigger_mode_set", trigger_mode.value)

    def trigger_frame(self, wait_accept: bool = True, wait_grabbing_end: bool = False,
                      custom_message: str | None = None) -> int:
        if not self.is_acquiring():
            raise PhoXiError("Acquisition not started")
        frame_id = self._unit().trigger(wait_accept, wait_grabbing_end)
        if frame_id < 0:
            raise PhoXiError(f"Failed to trigger frame, code: {frame_id}")
        return frame_id

    def get_frame(self, frame_id: int | None = None, timeout_ms: int = DEFAULT_GET_FRAME_TIMEOUT):
        return self._app.read_frame(self._device_id, frame_id if frame_id is not None and frame_id >= 0 else -1,
                                    timeout_ms)

    def get_frame_settings(self, components: list[str]):
        unit = self._unit()
        return {c: unit.frame_settings[c] for c in components if c in unit.frame_settings}, \
            {c: "not available" for c in components if c not in unit.frame_settings}

    def set_frame_settings(self, components: dict) -> dict:
        return self._unit().set_frame_settings(components)
