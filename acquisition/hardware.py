"""Wiring of a real station (``mode = "hardware"``): the arm server address from ``[arm]`` and the
scanner and camera backends from ``drivers/``.

The PhoXi (GigE Vision / PhoXi Control) and vision-module (RTSP) backends are not part of this
build yet; until they are, a hardware config fails here, at start, naming what is missing — never
by silently falling back to a simulator.
"""

from __future__ import annotations

from acquisition.daemon import DeviceSet
from acquisition.settings import WoundscanConfig
from drivers.errors import ConfigError


async def hardware_devices(cfg: WoundscanConfig) -> DeviceSet:
    if not cfg.arm.address:
        raise ConfigError("[arm] address: required on a hardware station (HOST:PORT of `woundscan arm-server "
                          "--backend kortex`)")
    raise ConfigError("mode = \"hardware\": this build has no real PhoXi or vision-module backend yet "
                      "(drivers/phoxi, drivers/realsense); run the simulated bench with --sim")
