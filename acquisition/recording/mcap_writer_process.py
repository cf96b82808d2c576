"""The MCAP writer process behind ``Recorder`` (``[recorder] writer_process = true``).

foxglove-sdk's ``Channel.log`` holds the GIL while it copies, CRCs and writes a message (measured:
a 2 ms sleeper overshot 64–100 ms per 20 MB message), so in the daemon's process it stalls the
event loop. This process owns the foxglove writer instead; ``woundscan.acquisition.recording.recorder`` keeps the queue,
flush timing, fsync, writeback and error diagnosis and sends requests over a pipe.

Started as ``python -m woundscan.acquisition.recording.mcap_writer_process FD NICE KEEP``: FD is its end of a
``multiprocessing`` duplex pipe, NICE the priority it lowers itself to, KEEP the freed memory
glibc's malloc may keep for reuse (``woundscan.acquisition.station.malloc``). It imports foxglove only
(~0.25 s to start), plus what a ``build`` request's function needs, on first use.

Requests (tuples; ``log``/``build`` carry their payload as following byte messages, ``logshm``
names a shared-memory block holding it (and gets a ``("freed", block_name)`` note once copied
out); these three get no answer, every other request gets
``None`` or, once the writer has failed, the error text): ``("ping",)``, ``("open", path,
options)``, ``("channel", cid, topic, schema_name, schema_data)``, ``("log", cid, log_time_ns)`` +
bytes, ``("logshm", cid, log_time_ns, block_name, n_bytes)``, ``("build", cid, log_time_ns,
n_buffers)`` + pickled (fn, args, kwargs) + n out-of-band buffers, ``("flush",)``, ``("metadata",
name, dict)``, ``("attach", kwargs)``, ``("close",)``.
"""

from __future__ import annotations

import os
import pickle
import sys
from multiprocessing.connection import Connection

NO_REPLY = ("log", "logshm", "build")  # streamed: an error is sticky and answers the next other request
# (a logshm gets a ("freed", block) note instead, as soon as its payload is copied out)


def _lower_priority(nice: int) -> None:
    # throughput work, like the NBV worker: below the daemon (whose raised or real-time priority a
    # child inherits) and the processes standing in for hardware; a writer behind only grows the queue
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.setpriority(os.PRIO_PROCESS, 0, max(nice, os.getpriority(os.PRIO_PROCESS, 0)))


def serve(conn: Connection) -> None:
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    compression = {"none": None, "lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd}
    ctx = foxglove.Context()
    writer = None
    channels = {}
    failed = None
    while True:
        try:
            req = conn.recv()
            data = conn.recv_bytes() if req[0] in ("log", "build") else None
            buffers = [conn.recv_bytes() for _ in range(req[3])] if req[0] == "build" else None
        except (EOFError, OSError):
            # the recorder went away without closing (the daemon killed, or crashed): leave the file
            # unfinished, as a writer inside the daemon would have; `woundscan recover` salvages it
            os._exit(0)
        op = req[0]
        try:
            if op == "logshm":  # a large payload, in one of the daemon's shared-memory blocks (POSIX
                # shm is /dev/shm on Linux; read as a file, so no resource tracker here claims it)
                try:
                    with open(os.path.join("/dev/shm", req[3]), "rb") as f:
                        data = f.read(req[4])
                finally:
                    conn.send(("freed", req[3]))  # copied out (or unreadable): the daemon may reuse it
                if failed is None:
                    channels[req[1]].log(data, log_time=req[2])
                continue
            if failed is not None:  # the writer is unusable after an error (disk full, I/O): say so
                if op not in NO_REPLY:
                    conn.send(failed)
                if op == "close":
                    os._exit(0)
                continue
            if op == "log":
                channels[req[1]].log(data, log_time=req[2])
                continue
            if op == "build":  # Recorder.write_built: build and serialise the message here
                fn, args, kwargs = pickle.loads(data, buffers=buffers)
                channels[req[1]].log(fn(*args, **kwargs).SerializeToString(), log_time=req[2])
                continue
            if op == "ping":
                pass
            elif op == "open":
                options = dict(req[2], compression=compression[req[2]["compression"]])
                writer = foxglove.open_mcap(req[1], allow_overwrite=True, context=ctx,
                                            writer_options=MCAPWriteOptions(**options))
                writer.flush()
            elif op == "channel":
                _, cid, topic, schema_name, schema_data = req
                channels[cid] = foxglove.Channel(
                    topic, schema=foxglove.Schema(name=schema_name, encoding="protobuf", data=schema_data),
                    message_encoding="protobuf", context=ctx)
            elif op == "flush":
                writer.flush()
            elif op == "metadata":
                writer.write_metadata(req[1], req[2])
            elif op == "attach":
                writer.attach(**req[1])
            elif op == "close":
                for ch in channels.values():
                    ch.close()
                writer.close()
                conn.send(None)
                os._exit(0)
            conn.send(None)
        except Exception as e:
            failed = f"{type(e).__name__}: {e}"
            if op not in NO_REPLY:
                conn.send(failed)


if __name__ == "__main__":
    import signal

    # Ctrl-C on the daemon's terminal, or a service manager's SIGTERM to the whole service, reaches
    # this process too; the daemon handles it and closes the recording through us
    # (woundscan.drivers.priority.leave_stop_signals_to_the_daemon says why; not imported here, to keep this
    # process's start-up light). EOF on the pipe or SIGKILL ends it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from woundscan.acquisition.station.malloc import keep_freed_memory

    _conn = Connection(int(sys.argv[1]))
    _lower_priority(int(sys.argv[2]))
    # each payload is read into a new bytes object: from reused heap pages, not fresh ones the
    # kernel zero-fills (that alone held the child's read of a 250 MB run at ~850 MB/s)
    keep_freed_memory(int(sys.argv[3]))
    serve(_conn)
