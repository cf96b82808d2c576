"""``woundscan devices``: what is connected, and does each configured device answer?

The first command an engineer runs at a new station. Every configured device is checked at once,
each with its own timeout: the arm server (``GetInfo`` and the vision module's calibration), the
PhoXi (connect, identity, intrinsics), the vision module (both RTSP streams decode) or the USB
RealSense (present by serial), the e-stop device (a valid heartbeat frame). What can be discovered
without configuration is listed too (GenTL devices, PhoXi Control devices, RealSense serials), so
the serials for ``station.toml`` can be read off here.

Exit status: 0 when every configured device answers; 1 when one does not (the line says why);
2 for a bad config.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable


@dataclass
class Check:
    device: str
    ok: bool | None  # None = informational (discovery, not configured)
    detail: str
    data: dict[str, Any] = field(default_factory=dict)

    def line(self) -> str:
        tag = {True: "OK  ", False: "FAIL", None: "info"}[self.ok]
        return f"{tag}  {self.device:<10} {self.detail}"


async def _timed(device: str, timeout_s: float, fn: Callable[[], Awaitable[Check]]) -> Check:
    try:
        return await asyncio.wait_for(fn(), timeout_s)
    except asyncio.TimeoutError:
        return Check(device, False, f"no answer within {timeout_s:g} s")
    except Exception as e:  # every failure is a line of the report, never a traceback
        return Check(device, False, f"{type(e).__name__}: {e}")


async def check_arm(address: str, timeout_s: float, tls=None, server_uid: int | None = None) -> Check:
    from woundscan.drivers.kinova.client import query_arm_server

    info, vision = await query_arm_server(address, timeout_s, tls=tls, server_uid=server_uid)
    cal = "vision calibration available" if vision is not None else "NO vision-module calibration"
    return Check("arm", True, f"{address}: {info.model} ({info.backend} backend, firmware {info.firmware_version}, "
                              f"{info.dof} joints, watchdog {info.watchdog_timeout_s * 1000:.0f} ms); {cal}",
                 {"model": info.model, "backend": info.backend, "firmware": info.firmware_version})


async def check_scanner(cfg, timeout_s: float) -> Check:
    if cfg.backend == "gige":
        from woundscan.drivers.phoxi.gige import probe
    else:
        from woundscan.drivers.phoxi.phoxi_control import probe
    r = await probe(cfg, timeout_s)
    intr = r.get("intrinsics", {})
    return Check("scanner", True, f"{r['device']}: answers; {intr.get('width')}×{intr.get('height')}",
                 {k: v for k, v in r.items() if k != "intrinsics"})


async def check_camera(cfg, timeout_s: float) -> Check:
    if cfg.backend == "rtsp":
        from woundscan.drivers.realsense import probe

        results = await probe(cfg, timeout_s)
        bad = [r for r in results if not r.ok]
        text = "; ".join(f"{r.kind} {r.location}: " + (f"{r.width}×{r.height} {r.format}" if r.ok else r.error)
                         for r in results)
        return Check("camera", not bad, text, {"streams": [asdict(r) for r in results]})
    from woundscan.drivers.realsense import list_devices

    devs = await asyncio.to_thread(list_devices)
    serials = [d.serial for d in devs]
    if cfg.serial is None:
        ok = len(devs) == 1
        why = "" if ok else f" (expected exactly one RealSense without a configured serial, found {len(devs)})"
        return Check("camera", ok, f"USB RealSense: {serials or 'none'}{why}")
    ok = cfg.serial in serials
    return Check("camera", ok, f"USB RealSense {cfg.serial}: " + ("present" if ok else f"not found (seen: "
                                                                                       f"{serials or 'none'})"))


async def check_estop(cfg) -> Check:
    from woundscan.safety.estop import EstopReader

    reader = EstopReader(cfg)
    await reader.open()  # waits for the first valid frame (first_frame_timeout_s)
    try:
        st = reader.state
        return Check("estop", True, f"{cfg.port}: heartbeat seq {st.last_seq}, e-stop "
                                    f"{'PRESSED' if st.pressed else 'released'}, enabling switch "
                                    f"{st.enable.name.lower()}")
    finally:
        await reader.close()


def _discover() -> list[Awaitable[Check]]:
    """What can be found without configuration (each lookup in a thread: vendor discovery blocks)."""

    async def gentl() -> Check:
        from woundscan.drivers.phoxi.gige import list_devices

        devs = await asyncio.to_thread(list_devices)
        return Check("gentl", None, "GigE Vision devices: " + (", ".join(
            f"{d.get('model')} serial {d.get('serial_number')}" for d in devs) or "none"), {"devices": devs})

    async def phoxi_control() -> Check:
        from woundscan.drivers.phoxi.phoxi_control import list_devices

        devs = await asyncio.to_thread(list_devices)
        return Check("phoxi-ctl", None, "PhoXi Control devices: " + (", ".join(
            str(d.get("id")) for d in devs) or "none"), {"devices": devs})

    async def realsense() -> Check:
        from woundscan.drivers.realsense import list_devices

        devs = await asyncio.to_thread(list_devices)
        return Check("realsense", None, "USB RealSense: " + (", ".join(f"{d.name} {d.serial}" for d in devs)
                                                             or "none"))

    async def soft(name: str, fn) -> Check:
        try:
            return await asyncio.wait_for(fn(), 10.0)
        except Exception as e:  # discovery that cannot run here is information, not a failure
            return Check(name, None, f"cannot look: {e}")

    return [soft("gentl", gentl), soft("phoxi-ctl", phoxi_control), soft("realsense", realsense)]


async def run_checks(cfg, timeout_s: float) -> list[Check]:
    jobs: list[Awaitable[Check]] = []
    if cfg.arm.address:
        jobs.append(_timed("arm", timeout_s + 2, lambda: check_arm(cfg.arm.address, timeout_s, cfg.arm.tls, cfg.arm.server_uid)))
    else:
        jobs.append(asyncio.sleep(0, Check("arm", None, "not configured ([arm] address)")))
    if cfg.scanner is not None:
        jobs.append(_timed("scanner", timeout_s + 5, lambda: check_scanner(cfg.scanner, timeout_s)))
    if cfg.camera is not None:
        jobs.append(_timed("camera", timeout_s + 5, lambda: check_camera(cfg.camera, timeout_s)))
    if cfg.estop is not None:
        jobs.append(_timed("estop", timeout_s + 2, lambda: check_estop(cfg.estop)))
    jobs += _discover()
    return list(await asyncio.gather(*jobs))


def run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.settings import load_config

    cfg = load_config(args.config, {"mode": "hardware"} if args.config else None)
    checks = asyncio.run(run_checks(cfg, args.timeout))
    if args.json:
        print(json.dumps([asdict(c) for c in checks], indent=2, default=str))
    else:
        for c in checks:
            print(c.line())
    failed = [c for c in checks if c.ok is False]
    if failed:
        print(f"{len(failed)} device(s) did not answer: {', '.join(c.device for c in failed)}", file=sys.stderr)
        return 1
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("devices", help="list connected devices and check that each configured one answers",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=None, help="station TOML (without: discovery only)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds per device check")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)
