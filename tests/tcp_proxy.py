"""A loopback TCP proxy in its own process, for pulling the cable between two real processes.

``python tests/tcp_proxy.py LISTEN_PORT TARGET_HOST:PORT`` prints ``READY``, then obeys lines on
stdin: ``cut`` drops every connection and stops listening (the peer sees the link die),
``restore`` listens again on the same port. Each command is answered with ``OK <command>``.
"""

from __future__ import annotations

import asyncio
import sys


class Proxy:
    def __init__(self, port: int, target: tuple[str, int]) -> None:
        self.port = port
        self.target = target
        self.server: asyncio.base_events.Server | None = None
        self.writers: set[asyncio.StreamWriter] = set()

    async def restore(self) -> None:
        if self.server is None:
            self.server = await asyncio.start_server(self.accept, "127.0.0.1", self.port, reuse_address=True)

    async def cut(self) -> None:
        if self.server is not None:
            self.server.close()
            self.server = None
        for w in list(self.writers):
            w.transport.abort()
        self.writers.clear()

    async def accept(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection(*self.target)
        except OSError:
            w.transport.abort()
            return
        self.writers.update((w, uw))
        await asyncio.gather(self.pump(r, uw), self.pump(ur, w))

    async def pump(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            while data := await r.read(65536):
                w.write(data)
                await w.drain()
        except (OSError, ConnectionError):
            pass
        finally:
            self.writers.discard(w)
            w.transport.abort()


async def main() -> None:
    port = int(sys.argv[1])
    host, tport = sys.argv[2].rsplit(":", 1)
    p = Proxy(port, (host, int(tport)))
    await p.restore()
    print("READY", flush=True)
    loop = asyncio.get_running_loop()
    while line := await loop.run_in_executor(None, sys.stdin.readline):
        cmd = line.strip()
        if cmd == "cut":
            await p.cut()
        elif cmd == "restore":
            await p.restore()
        print(f"OK {cmd}", flush=True)
    await p.cut()


if __name__ == "__main__":
    asyncio.run(main())
