"""A loopback stream proxy in its own process, for pulling the cable between two real processes.

``python tests/tcp_proxy.py LISTEN TARGET`` (each a port / ``HOST:PORT`` or a ``unix:/path``
socket; a unix listener is made 0600) prints ``READY``, then obeys lines on
stdin: ``cut`` drops every connection and stops listening (the peer sees the link die),
``restore`` listens again on the same port. Each command is answered with ``OK <command>``.
"""

from __future__ import annotations

import asyncio
import os
import sys


class Proxy:
    def __init__(self, listen: str, target: str) -> None:
        self.listen = listen
        self.target = target
        self.server: asyncio.base_events.Server | None = None
        self.writers: set[asyncio.StreamWriter] = set()

    async def restore(self) -> None:
        if self.server is None:
            if self.listen.startswith("unix:"):
                path = self.listen[5:]
                if os.path.exists(path):
                    os.unlink(path)
                self.server = await asyncio.start_unix_server(self.accept, path)
                os.chmod(path, 0o600)
            else:
                port = int(self.listen.rpartition(":")[2])
                self.server = await asyncio.start_server(self.accept, "127.0.0.1", port, reuse_address=True)

    async def cut(self) -> None:
        if self.server is not None:
            self.server.close()
            self.server = None
        for w in list(self.writers):
            w.transport.abort()
        self.writers.clear()

    async def accept(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            if self.target.startswith("unix:"):
                ur, uw = await asyncio.open_unix_connection(self.target[5:])
            else:
                host, port = self.target.rsplit(":", 1)
                ur, uw = await asyncio.open_connection(host, int(port))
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
    p = Proxy(sys.argv[1], sys.argv[2])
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
