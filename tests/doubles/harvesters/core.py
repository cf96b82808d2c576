"""``harvesters.core`` double (API of harvesters 1.4.3) over the simulated units of ``harvesters._fake``."""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Union

import numpy

from genicam.genapi import NodeMap
from genicam.gentl import (PAYLOADTYPE_INFO_IDS, AccessDeniedException, InvalidHandleException,
                           ResourceInUseException, TimeoutException)
from harvesters import _fake


class DeviceInfo:
    """Properties of a discovered device (GenTL Device Information module)."""

    search_keys = ["access_status", "display_name", "id_", "model", "parent", "serial_number", "tl_type",
                   "user_defined_name", "vendor", "version"]

    def __init__(self, dev: "_fake.FakePhoxiGige") -> None:
        self._dev = dev
        self.id_ = f"{dev.vendor}_{dev.serial}"
        self.vendor = dev.vendor
        self.model = dev.model
        self.tl_type = "GEV"
        self.display_name = f"{dev.model} ({dev.serial})"
        self.access_status = 4 if (dev.opened or dev.held_by_other) else 1  # BUSY / READWRITE
        self.user_defined_name = ""
        self.serial_number = dev.serial
        self.version = dev.firmware
        self.parent = None
        self._property_dict = {k: getattr(self, k) for k in self.search_keys}

    @property
    def property_dict(self):
        return self._property_dict

    def __repr__(self):
        return str(self._property_dict)


class Component2DImage:
    def __init__(self, part: "_fake.Part") -> None:
        self._part = part
        self._data = part.data

    @property
    def data(self) -> numpy.ndarray:
        return self._data

    @property
    def width(self) -> int:
        return self._part.width

    @property
    def height(self) -> int:
        return self._part.height

    @property
    def data_format(self) -> str:
        return self._part.data_format

    @property
    def num_components_per_pixel(self) -> float:
        return self._part.per_pixel

    @property
    def x_offset(self) -> int:
        return 0

    @property
    def y_offset(self) -> int:
        return 0

    @property
    def x_padding(self) -> int:
        return 0

    @property
    def y_padding(self) -> int:
        return 0

    def __repr__(self):
        return f"{self.width} x {self.height}, {self.data_format}, {self.data.size} elements"


class PayloadMultiPart:
    def __init__(self, raw: "_fake.RawBuffer") -> None:
        self._components = [Component2DImage(p) for p in raw.parts]

    @property
    def payload_type(self):
        return PAYLOADTYPE_INFO_IDS.PAYLOAD_TYPE_MULTI_PART

    @property
    def components(self) -> List[Component2DImage]:
        return self._components


class Buffer:
    """A filled buffer; ``queue()`` (or leaving the ``with`` block) hands it back to the acquirer.

    After ``queue()`` the memory belongs to the producer again: the double overwrites it, as a
    real producer does when the next frame lands, so a consumer that keeps views into it sees garbage.
    """

    def __init__(self, raw: "_fake.RawBuffer", ia: "ImageAcquirer") -> None:
        self._raw = raw
        self._ia = ia
        self._payload = PayloadMultiPart(raw)
        self._queued = False

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc_val, exc_tb):
        self.queue()

    @property
    def payload(self):
        return self._payload

    @property
    def timestamp_ns(self) -> int:
        return self._raw.timestamp_ns

    @property
    def timestamp(self) -> int:
        return self._raw.timestamp_ns

    @property
    def timestamp_frequency(self) -> int:
        return 1_000_000_000

    def queue(self):
        if self._queued:
            return
        self._queued = True
        for p in self._raw.parts:
            if p.data.dtype.kind == "f":
                p.data.fill(numpy.nan)
            else:
                p.data.fill(0)
        self._ia._dev.log.append(("queue",))


class RemoteDevice:
    def __init__(self, dev) -> None:
        self._node_map = NodeMap(dev)

    @property
    def node_map(self) -> NodeMap:
        return self._node_map


class ImageAcquirer:
    def __init__(self, *, parent: "Harvester", dev: "_fake.FakePhoxiGige") -> None:
        self._parent = parent
        self._dev = dev
        self._remote_device = RemoteDevice(dev)
        self._is_valid = True
        self._is_acquiring = False

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc_val, exc_tb):
        self.destroy()

    def is_valid(self) -> bool:
        return self._is_valid

    @property
    def remote_device(self) -> RemoteDevice:
        self._check_valid()
        return self._remote_device

    def _check_valid(self) -> None:
        if not self._is_valid:
            raise InvalidHandleException("the ImageAcquirer has been destroyed (or Harvester.update() made "
                                         "it obsolete)")

    def is_acquiring(self) -> bool:
        return self._is_acquiring

    def start(self, *, run_as_thread: bool = False) -> None:
        self._check_valid()
        if self._is_acquiring:
            return
        self._dev.log.append(("start",))
        nm = self._remote_device.node_map
        nm.TLParamsLocked.value = 1
        nm.AcquisitionStart.execute()
        self._is_acquiring = True

    def stop(self) -> None:
        if not self._is_acquiring:
            return
        self._is_acquiring = False
        self._dev.log.append(("stop",))
        nm = self._remote_device.node_map
        # harvesters logs and swallows GenApi errors here (the device may be gone)
        from genicam.genapi import GenericException as GenApiError

        try:
            nm.AcquisitionStop.execute()
        except GenApiError:
            pass
        try:
            nm.TLParamsLocked.value = 0
        except GenApiError:
            pass
        self._dev.flush()  # buffers are flushed and revoked: frames not fetched are gone

    def fetch(self, *, timeout: float = 0, is_raw: bool = False, cycle_s: float = None) -> Buffer:
        self._check_valid()
        self._dev.log.append(("fetch", timeout))
        raw = self._dev.wait_buffer(timeout if timeout > 0 else 3600.0)
        if raw is None:
            raise TimeoutException()
        return Buffer(raw, self)

    def try_fetch(self, *, timeout: float, is_raw: bool = False) -> Optional[Buffer]:
        self._check_valid()
        raw = self._dev.wait_buffer(timeout)
        return None if raw is None else Buffer(raw, self)

    def destroy(self) -> None:
        if not self._is_valid:
            return
        self.stop()
        self._dev.log.append(("destroy",))
        self._dev.opened = False
        self._is_valid = False
        if self in self._parent._ias:
            self._parent._ias.remove(self)


class Harvester:
    def __init__(self, *, profile=False, logger=None, do_clean_up: bool = True, config=None) -> None:
        self._cti_files: List[str] = []
        self._device_info_list: List[DeviceInfo] = []
        self._ias: List[ImageAcquirer] = []
        self._valid = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc_val, exc_tb):
        self.reset()

    @property
    def files(self) -> List[str]:
        return self._cti_files

    @property
    def cti_files(self) -> List[str]:
        return self._cti_files

    @property
    def device_info_list(self) -> List[DeviceInfo]:
        return self._device_info_list

    @property
    def image_acquirers(self) -> List[ImageAcquirer]:
        return self._ias

    def add_file(self, file_path: str, check_existence: bool = False, check_validity: bool = False) -> None:
        if check_existence and not os.path.exists(file_path):
            raise FileNotFoundError
        if check_validity:
            try:
                with open(file_path, "rb") as f:
                    magic = f.read(4)
            except OSError:
                raise OSError(f"{file_path}: cannot open shared object file: No such file or directory")
            if magic != _fake.ELF_MAGIC:
                raise OSError(f"{file_path}: invalid ELF header")
        if file_path not in self._cti_files:
            self._cti_files.append(file_path)

    def remove_file(self, file_path: str) -> None:
        if file_path in self._cti_files:
            self._cti_files.remove(file_path)

    def update(self) -> None:
        for ia in list(self._ias):  # the real update() makes existing acquirers obsolete
            ia.destroy()
        self._device_info_list = []
        if not self._cti_files:
            return
        for dev in _fake.DEVICES.values():
            dev.log.append(("update",))
            if dev.hidden_updates > 0:
                dev.hidden_updates -= 1
                continue
            if dev.online:
                self._device_info_list.append(DeviceInfo(dev))

    def create(self, search_key: Optional[Union[int, Dict[str, str], DeviceInfo]] = None, *,
               config=None) -> ImageAcquirer:
        if type(search_key) is int:
            info = self.device_info_list[search_key]
        elif type(search_key) is DeviceInfo:
            if search_key not in self.device_info_list:
                raise ValueError(1, 2)
            info = search_key
        elif type(search_key) is dict:
            candidates = [c for c in self.device_info_list
                          if all(not v or getattr(c, k, None) == v for k, v in search_key.items())]
            if len(candidates) > 1:
                raise ValueError("multiple devices found: provide sufficient search key")
            if not candidates:
                raise ValueError("no device found: provide sufficient search key")
            info = candidates[0]
        elif search_key is None:
            if not self.device_info_list:
                raise ValueError("no device available: check the system setup")
            info = self.device_info_list[0]
        else:
            raise ValueError("undefined search key given: provide valid search key")
        dev = info._dev
        with dev.lock:
            if dev.held_by_other:
                raise AccessDeniedException("GenTL: DevOpen: device is opened by another application "
                                            "(GC_ERR_ACCESS_DENIED)")
            if dev.opened:
                raise ResourceInUseException("GenTL: DevOpen: device already open (GC_ERR_RESOURCE_IN_USE)")
            if not dev.online:
                raise AccessDeniedException("GenTL: DevOpen: device not reachable (GC_ERR_ACCESS_DENIED)")
            dev.opened = True
            dev.log.append(("open", dict(search_key) if isinstance(search_key, dict) else search_key))
        ia = ImageAcquirer(parent=self, dev=dev)
        self._ias.append(ia)
        return ia

    def create_image_acquirer(self, list_index=None, *, id_=None, vendor=None, model=None, tl_type=None,
                              user_defined_name=None, serial_number=None, version=None, **kw) -> ImageAcquirer:
        key = {k: v for k, v in dict(id_=id_, vendor=vendor, model=model, tl_type=tl_type,
                                     user_defined_name=user_defined_name, serial_number=serial_number,
                                     version=version).items() if v}
        return self.create(list_index if list_index is not None else (key or None))

    def reset(self) -> None:
        for ia in list(self._ias):
            ia.destroy()
        for dev in _fake.DEVICES.values():
            if self._cti_files:
                dev.log.append(("reset",))
        self._cti_files = []
        self._device_info_list = []
