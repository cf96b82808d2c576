"""What both real PhoXi backends share: one vendor thread, error translation, reconnect with back-off.

Threading. Every vendor call (harvesters/GenTL, phoxi-api) blocks, and both are thin layers over C
libraries called through SWIG/ctypes that may hold the GIL for the duration of a call. So they run
on one dedicated worker thread per device, never on the event loop, and each submitted call is
short and bounded by its own vendor-side timeout (a fetch waits at most ``fetch_timeout_s``) —
the daemon's loop keeps serving the arm watchdog meanwhile, and a cancelled scan leaves the worker
free again soon after. One thread (not a pool) because neither vendor object is documented as
thread-safe: calls to a device stay serialised in submission order.

Link state. ``Device.connected`` is the caller's session (connect() … close()). Inside it the
link may drop: the scan that sees it raises ``DeviceDisconnected``, the vendor objects are
released, and the next scan first reconnects with bounded, doubling back-off
(``ReconnectConfig``), then scans.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from abc import abstractmethod
from typing import Any, Callable, TypeVar

from woundscan.core.errors import BadFrame, DeviceBusy, DeviceDisconnected, DeviceError
from woundscan.drivers.phoxi.config import PhoxiControlConfig, PhoxiGigeConfig
from woundscan.drivers.phoxi.convert import PhoxiNativeFrame, native_to_scanframe
from woundscan.core.sensors import Scanner
from woundscan.core.types import CameraIntrinsics, ScanFrame

log = logging.getLogger(__name__)
R = TypeVar("R")


class PhoxiBackend(Scanner):
    def __init__(self, cfg: PhoxiGigeConfig | PhoxiControlConfig) -> None:
        super().__init__(cfg.device_name)
        self.config = cfg
        self.default_scan_timeout_s = cfg.scan_timeout_s
        self.connect_timeout_s = cfg.connect_timeout_s
        self._intrinsics: CameraIntrinsics = cfg.nominal_intrinsics
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._link_up = False
        self._scanning = False
        self._frame_id = 0
        self.reconnects = 0  # successful reconnects since connect()
        self.last_reconnect_delays: list[float] = []  # back-off waits of the last reconnect

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def link_up(self) -> bool:
        return self._link_up

    # ---- the vendor thread ---------------------------------------------------------------------------
    async def _call(self, operation: str, fn: Callable[..., R], *args: Any) -> R:
        """Run one blocking vendor call on the device's worker thread; translate its exceptions."""
        if self._executor is None:
            raise DeviceDisconnected(self.name, operation, "no vendor session (closed)")
        fut = self._executor.submit(fn, *args)
        try:
            return await asyncio.wrap_future(fut)
        except DeviceError:
            raise
        except asyncio.CancelledError:
            raise
        except Exception as e:
            raise self._translate(operation, e) from e

    @abstractmethod
    def _translate(self, operation: str, e: Exception) -> DeviceError:
        """Map a vendor exception to the typed error (DeviceTimeout, DeviceDisconnected, …)."""

    # ---- Device primitives -----------------------------------------------------------------------------
    async def _connect(self) -> None:
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"{self.name}-vendor")
        try:
            await self._open()
        except BaseException:
            await self._release_quietly()
            self._shutdown_executor()
            raise
        self._link_up = True
        self.reconnects = 0

    async def _close(self) -> None:
        try:
            await self._release()
        finally:
            self._link_up = False
            self._shutdown_executor()

    def _shutdown_executor(self) -> None:
        ex, self._executor = self._executor, None
        if ex is not None:
            # do not wait: a call still blocked in the vendor library ends at its own timeout
            ex.shutdown(wait=False, cancel_futures=True)

    async def _scan(self) -> ScanFrame:
        if self._scanning:
            raise DeviceBusy(self.name, "scan", "a scan is already running")
        self._scanning = True
        try:
            if not self._link_up:
                await self.reconnect()
            try:
                return await self._acquire()
            except DeviceDisconnected:
                self._link_up = False
                await self._release_quietly()
                raise
        finally:
            self._scanning = False

    async def reconnect(self) -> None:
        """Drop whatever is left of the vendor session and open it again, with bounded back-off.

        Raises ``DeviceDisconnected`` (naming the attempts and the last error) when every attempt
        failed, ``DeviceBusy`` at once when the device is held by another client.
        """
        self._require_connected("reconnect")
        await self._release_quietly()
        delays = self.config.reconnect.delays()
        self.last_reconnect_delays = []
        last: Exception | None = None
        for attempt in range(self.config.reconnect.max_attempts):
            if attempt:
                d = delays[attempt - 1]
                self.last_reconnect_delays.append(d)
                await asyncio.sleep(d)
            try:
                await self._open()
            except DeviceBusy:
                await self._release_quietly()
                raise
            except DeviceError as e:
                last = e
                log.info("%s: reconnect attempt %d failed: %s", self.name, attempt + 1, e)
                await self._release_quietly()
                continue
            self._link_up = True
            self.reconnects += 1
            return
        raise DeviceDisconnected(self.name, "reconnect",
                                 f"gave up after {self.config.reconnect.max_attempts} attempts; last: "
                                 f"{last.detail if isinstance(last, DeviceError) else last}") from last

    async def _release_quietly(self) -> None:
        try:
            await self._release()
        except Exception as e:  # the link is already gone; releasing is best effort
            log.debug("%s: release after link loss: %s", self.name, e)

    async def _convert(self, native: PhoxiNativeFrame, intrinsics: CameraIntrinsics) -> ScanFrame:
        """The shared conversion, off the loop (numpy over ~3 M pixels; it releases the GIL)."""
        try:
            return await asyncio.to_thread(native_to_scanframe, native, intrinsics, self.name)
        except BadFrame as e:  # name the operation the caller called, not the internal step
            raise BadFrame(self.name, "scan", e.detail) from e

    def _next_frame_id(self) -> int:
        self._frame_id += 1
        return self._frame_id

    @staticmethod
    def _now() -> float:
        return time.time()

    # ---- backend primitives ------------------------------------------------------------------------------
    @abstractmethod
    async def _open(self) -> None:
        """Open and configure the vendor session (software trigger, components) and start acquisition."""

    @abstractmethod
    async def _release(self) -> None:
        """Stop acquisition and release every vendor object; safe to call when nothing is open."""

    @abstractmethod
    async def _acquire(self) -> ScanFrame:
        """Trigger one frame, fetch it, convert it."""
