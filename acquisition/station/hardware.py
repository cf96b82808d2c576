"""Wiring of a real station (``mode = "hardware"``): the arm server from ``[arm]``, the PhoXi from
``[scanner]``, the vision module (or a USB RealSense) from ``[camera]``, the e-stop device from
``[estop]`` and the mount transforms from ``[calibration]``.

Everything a station needs is checked here, at start, and every gap is named at once — never a
silent fallback to a simulator or to a nominal scanner mount (the safety gate builds the scanner
body from it). The vision module's intrinsics and depth-to-colour transform are read from the arm
service (Kortex keeps them on the arm), before the daemon connects the devices.
"""

from __future__ import annotations

import numpy as np

from woundscan.acquisition.station.daemon import DeviceSet
from woundscan.acquisition.settings import WoundscanConfig
from woundscan.core.errors import ConfigError, DeviceError
from woundscan.core.types import Calibration, default_calibration


def missing_for_hardware(cfg: WoundscanConfig) -> list[str]:
    """What a hardware station config lacks, one line per gap (empty = complete)."""
    gaps = []
    if not cfg.arm.address:
        gaps.append("[arm] address: HOST:PORT of the station's `woundscan arm-server --backend kortex`")
    if cfg.scanner is None:
        gaps.append('[scanner]: the PhoXi M (backend = "gige" with serial, or "phoxi-control" with device_id)')
    if cfg.camera is None:
        gaps.append('[camera]: the vision module (backend = "rtsp", host = the arm\'s IP) or a USB RealSense')
    if cfg.calibration.T_flange_scanner is None:
        gaps.append("[calibration] T_flange_scanner: the scanner's hand-eye calibration (4×4, metres); the "
                    "safety gate models the scanner body from it")
    if cfg.estop is None and cfg.supervisor.require_estop_device:
        gaps.append("[estop] port: the e-stop / enabling device's serial port (or set "
                    "[supervisor] require_estop_device = false, which a clinical station must not)")
    if cfg.sim is not None:
        gaps.append("[sim]: remove it; a hardware station has no simulated devices")
    return gaps


async def station_calibration(cfg: WoundscanConfig, timeout_s: float = 5.0) -> Calibration:
    """The station's calibration: the configured mounts plus the vision module's own calibration
    as the arm service reports it."""
    from woundscan.drivers.kinova.client import query_arm_server

    nominal = default_calibration()
    try:
        _, vision = await query_arm_server(cfg.arm.address, timeout_s, tls=cfg.arm.tls,
                                          server_uid=cfg.arm.server_uid)
    except DeviceError as e:
        raise ConfigError(f"[arm] address {cfg.arm.address}: cannot read the vision module's calibration: "
                          f"{e}") from None
    c = cfg.calibration
    return Calibration(
        T_flange_scanner=np.array(c.T_flange_scanner, dtype=np.float64),
        T_flange_color=np.array(c.T_flange_color, dtype=np.float64) if c.T_flange_color else nominal.T_flange_color,
        T_color_depth=vision.T_color_depth if vision is not None else nominal.T_color_depth,
        color_intrinsics=vision.color if vision is not None else nominal.color_intrinsics,
        depth_intrinsics=vision.depth if vision is not None else nominal.depth_intrinsics,
        scanner_intrinsics=None)  # the scanner reports its own on connect


async def hardware_devices(cfg: WoundscanConfig) -> DeviceSet:
    gaps = missing_for_hardware(cfg)
    if gaps:
        raise ConfigError("mode = \"hardware\" needs: " + "; ".join(gaps))
    from woundscan.drivers.phoxi.config import make_scanner
    from woundscan.drivers.realsense import make_camera

    calibration = await station_calibration(cfg)
    scanner = make_scanner(cfg.scanner)
    camera = make_camera(cfg.camera, calibration)
    return DeviceSet(cfg.arm.address, scanner, camera, cfg.estop, calibration)
