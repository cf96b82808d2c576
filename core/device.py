"""The base of every async device: connect/close with timeouts, errors that name device and operation.

The public methods own timeouts and error translation; a backend implements the private
primitives (``_connect``, ``_close`` and the device's own, e.g. ``_scan``). That keeps every backend
small and makes it impossible for one of them to forget a timeout (python-can / ophyd-async style).
"""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from typing import Awaitable, TypeVar

from woundscan.core.errors import DeviceDisconnected, DeviceError, DeviceTimeout

R = TypeVar("R")


class Device(ABC):
    #: what ``connect()`` allows when the caller names no timeout; a backend whose config carries its
    #: own (the PhoXi's open + configure, the RTSP streams' first frames) sets it from there, so the
    #: daemon never cuts a device's configured wait short with a generic one.
    connect_timeout_s: float = 10.0

    def __init__(self, name: str) -> None:
        self.name = name
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    async def connect(self, timeout_s: float | None = None) -> None:
        await self._guard("connect", self._connect(), self.connect_timeout_s if timeout_s is None else timeout_s)
        self._connected = True

    async def close(self, timeout_s: float = 5.0) -> None:
        if not self._connected:
            return
        try:
            await self._guard("close", self._close(), timeout_s)
        finally:
            self._connected = False

    def _require_connected(self, operation: str) -> None:
        if not self._connected:
            raise DeviceDisconnected(self.name, operation, "not connected (call connect() first)")

    async def _guard(self, operation: str, aw: Awaitable[R], timeout_s: float) -> R:
        """Await ``aw`` with a timeout; translate anything unexpected into a DeviceError naming us."""
        try:
            return await asyncio.wait_for(aw, timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise DeviceTimeout(self.name, operation, f"no answer within {timeout_s:.3g} s") from e
        except DeviceError:
            raise
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task is None or task.cancelling():
                raise  # we are being cancelled: pass it on
            # Nobody cancelled us: the library cancelled the call under us (grpc.aio does when its
            # channel closes on a lost link). Letting that escape would cancel the caller's task
            # (a whole scan, with its outcome) for what is a link failure.
            raise DeviceDisconnected(self.name, operation, "the call was cancelled by the link (closed under it)") \
                from None
        except Exception as e:  # vendor exceptions are translated at the boundary
            raise DeviceError(self.name, operation, f"{type(e).__name__}: {e}") from e

    @abstractmethod
    async def _connect(self) -> None: ...

    @abstractmethod
    async def _close(self) -> None: ...

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
