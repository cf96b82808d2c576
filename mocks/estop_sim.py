"""A simulated WSE1 e-stop / enabling device behind a pseudo-terminal.

The simulator owns the master side of a pty; the reader under test opens the slave path exactly
as it would open ``/dev/ttyUSB0`` (optionally through a symlink, like a udev
``/dev/serial/by-id`` link, so a "re-plugged" device can come back under the same name). It runs
in its own thread with its own clock, so a blocked event loop in the host does not stop the
heartbeat — like real hardware.

Fault hooks: ``press`` / ``release``, ``set_enable``, ``stop_sending`` / ``resume_sending``,
``corrupt_next(n)`` (flip a byte in the next n frames so their CRC fails), ``send_raw`` (arbitrary
bytes, e.g. line noise), ``freeze_sequence`` (a stuck device repeating one sequence number),
``set_flags`` (device fault bits), ``unplug`` (close the pty: the host sees EIO).

Run standalone for end-to-end tests with separate processes::

    python -m woundscan.mocks.estop_sim [--link PATH] [--period-s 0.02] [--enable middle]

prints ``PORT <path>`` on stdout, then accepts one command per stdin line: ``press``, ``release``,
``enable released|middle|panic``, ``silence``, ``resume``, ``corrupt N``, ``garbage``, ``freeze``,
``unfreeze``, ``flags HEX``, ``quit``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import time
import tty
from pathlib import Path

from woundscan.safety.estop import SEQ_MODULO, EnablePosition, EstopFrame, encode_frame


class EstopSim:
    def __init__(self, period_s: float = 0.02, *, pressed: bool = False,
                 enable: EnablePosition = EnablePosition.MIDDLE, link: str | Path | None = None,
                 sending: bool = True) -> None:
        if not 0.001 <= period_s <= 1.0:
            raise ValueError(f"EstopSim: period_s must be within 0.001..1 s, got {period_s}")
        self.period_s = period_s
        self.late_warn_s = 2.0 * period_s
        self._link = Path(link) if link is not None else None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pressed = pressed
        self._enable = EnablePosition(enable)
        self._flags = 0
        self._seq = 0
        self._sending = sending
        self._frozen = False
        self._corrupt = 0
        self._raw: list[bytes] = []
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path = ""
        self._thread: threading.Thread | None = None
        self.frames_sent = 0
        # time.monotonic() just before the write of: the last frame (good or corrupt), the last good
        # one, the first frame carrying the last press/release/enable change
        self.last_frame_monotonic = 0.0
        self.last_good_frame_monotonic = 0.0
        self.change_monotonic = 0.0

    # ---- lifecycle ----------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The path a reader opens: the symlink if one was requested, else the pty slave."""
        return str(self._link) if self._link is not None else self._slave_path

    def start(self) -> "EstopSim":
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation: a serial line carries bytes verbatim
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_path = os.ttyname(slave)
        if self._link is not None:
            tmp = self._link.with_name(self._link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self._slave_path)
            os.replace(tmp, self._link)  # atomic, like udev re-creating a by-id link
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="estop-sim", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_fds()

    def unplug(self) -> None:
        """Close the pty (the host sees EIO / hang-up), keep the object for a later ``start()``."""
        self.close()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> "EstopSim":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- fault hooks ----------------------------------------------------------------------------
    def _change(self, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, v)
        self._wake.set()  # a real device reports a change immediately, not at the next period

    def press(self) -> None:
        self._change(_pressed=True)

    def release(self) -> None:
        self._change(_pressed=False)

    def set_enable(self, position: EnablePosition | int | str) -> None:
        if isinstance(position, str):
            position = EnablePosition[position.upper()]
        self._change(_enable=EnablePosition(position))

    def set_flags(self, flags: int) -> None:
        self._change(_flags=int(flags) & 0xFF)

    def stop_sending(self) -> None:
        self._change(_sending=False)

    def resume_sending(self) -> None:
        self._change(_sending=True)

    def corrupt_next(self, n: int) -> None:
        self._change(_corrupt=int(n))

    def freeze_sequence(self, frozen: bool = True) -> None:
        self._change(_frozen=bool(frozen))

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            self._raw.append(bytes(data))
        self._wake.set()

    # ---- the device loop -------------------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        last_state = None
        while not self._stop.is_set():
            timeout = max(0.0, next_t - time.monotonic())
            woke = self._wake.wait(timeout)
            self._wake.clear()
            if self._stop.is_set():
                break
            with self._lock:
                raw, self._raw = self._raw, []
                state = (self._pressed, self._enable, self._flags)
                sending, frozen = self._sending, self._frozen
                corrupt = self._corrupt > 0
            for chunk in raw:
                self._write(chunk)
            now = time.monotonic()
            changed = state != last_state
            if not (now >= next_t or (woke and changed)):
                continue
            if now - next_t > self.late_warn_s:
                # the device process itself was late (a real device never is): say so, or a
                # heartbeat loss on the host side is a mystery
                sys.stderr.write(f"estop-sim: frame {self._seq} sent {(now - next_t) * 1000:.0f} ms late\n")
            if sending:
                frame = encode_frame(EstopFrame(self._seq, state[0], state[1], state[2]))
                if corrupt:
                    b = bytearray(frame)
                    b[7] ^= 0x01  # inside the sequence field: CRC catches it
                    frame = bytes(b)
                    with self._lock:
                        self._corrupt -= 1
                t_write = time.monotonic()  # before the write: the reader may act before we return
                if self._write(frame):
                    self.frames_sent += 1
                    self.last_frame_monotonic = t_write
                    if not corrupt:
                        self.last_good_frame_monotonic = t_write
                    if changed:
                        self.change_monotonic = t_write
                        last_state = state
                if not frozen:
                    self._seq = (self._seq + 1) % SEQ_MODULO
            next_t = max(next_t + self.period_s, now) if now >= next_t else next_t

    def _write(self, data: bytes) -> bool:
        fd = self._master
        if fd is None:
            return False
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            # nobody reading and the pty buffer is full: a real line just drops bytes (said, so a
            # heartbeat loss on the host side can be told apart from a late host)
            sys.stderr.write(f"estop-sim: frame dropped, the line is full ({len(data)} bytes)\n")
            return False
        except OSError:
            return False
        if n < len(data):
            sys.stderr.write(f"estop-sim: short write {n} of {len(data)} bytes\n")
        return True


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m woundscan.mocks.estop_sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--link", help="create this symlink to the pty slave (stable device name)")
    ap.add_argument("--period-s", type=float, default=0.02)
    ap.add_argument("--enable", choices=["released", "middle", "panic"], default="middle")
    ap.add_argument("--pressed", action="store_true")
    ap.add_argument("--managed", action="store_true",
                    help="started by a daemon's simulated bench: ignore SIGINT/SIGTERM, which are the daemon's")
    ap.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                    help="SCHED_RR priority 1..99: a real device is never late, a time-shared process can be")
    args = ap.parse_args(argv)
    if args.managed:
        # A stand-in for an external device: a stop signal to the group of the daemon that started
        # it (Ctrl-C, a service manager's SIGTERM) must not unplug it, or the daemon goes SAFE on a
        # lost e-stop link instead of stopping in order. "quit" on stdin, EOF or SIGKILL end it.
        from woundscan.drivers.priority import leave_stop_signals_to_the_daemon

        leave_stop_signals_to_the_daemon()
    if args.realtime_priority is not None:
        from woundscan.drivers.priority import set_realtime

        set_realtime(args.realtime_priority, "estop-sim", quiet=True)  # before the device thread starts: it inherits
    sim = EstopSim(args.period_s, pressed=args.pressed, enable=EnablePosition[args.enable.upper()], link=args.link)
    sim.start()
    print(f"PORT {sim.port}", flush=True)
    try:
        for line in sys.stdin:
            cmd, *rest = (line.split() or [""])
            if cmd == "press":
                sim.press()
            elif cmd == "release":
                sim.release()
            elif cmd == "enable" and rest:
                sim.set_enable(rest[0])
            elif cmd == "silence":
                sim.stop_sending()
            elif cmd == "resume":
                sim.resume_sending()
            elif cmd == "corrupt":
                sim.corrupt_next(int(rest[0]) if rest else 3)
            elif cmd == "garbage":
                sim.send_raw(b"\x00\xff#noise#\x13\n")
            elif cmd == "freeze":
                sim.freeze_sequence(True)
            elif cmd == "unfreeze":
                sim.freeze_sequence(False)
            elif cmd == "flags" and rest:
                sim.set_flags(int(rest[0], 16))
            elif cmd == "quit":
                break
            elif cmd:
                print(f"ERR unknown command {cmd!r}", flush=True)
                continue
            print(f"OK {cmd}", flush=True)
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
