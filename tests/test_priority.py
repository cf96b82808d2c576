"""Scheduling priority: the daemon raises its own, workers drop theirs, bench devices go real-time.

Run in a child process each, so the test process's own priority is untouched.
"""

import os
import subprocess
import sys
import textwrap

import pytest

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="raising priority needs root or CAP_SYS_NICE")


def _run(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(__file__)))
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


@needs_root
def test_raise_priority_sets_every_existing_thread_and_children_inherit():
    out = _run("""
        import os, threading, time
        from woundscan.drivers.priority import raise_priority
        ev = threading.Event()
        t = threading.Thread(target=ev.wait); t.start()          # exists before the call
        assert raise_priority(-7, "test")
        tids = [int(x) for x in os.listdir('/proc/self/task')]
        seen = {os.getpriority(os.PRIO_PROCESS, tid) for tid in tids}
        t2 = threading.Thread(target=lambda: print('child', os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        t2.start(); t2.join(); ev.set(); t.join()
        print('all', sorted(seen))
    """)
    assert "all [-7]" in out and "child -7" in out


@needs_root
def test_worker_drops_to_time_sharing_and_nice_10_whatever_it_inherited():
    out = _run("""
        import os
        from woundscan.drivers.priority import raise_priority, set_realtime, lower_priority
        assert raise_priority(-10, "test") and set_realtime(3, "test")
        before = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
        lower_priority()
        after = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
        print(before[0] == os.SCHED_RR, before[1], after[0] == os.SCHED_OTHER, after[1])
    """)
    assert out == "True -10 True 10"


def test_not_permitted_is_a_warning_not_a_crash():
    # nobody may run at nice -20 after dropping to +19 without CAP_SYS_NICE: emulate with an unprivileged
    # setuid child when root, else the plain call already lacks the privilege
    code = """
        import logging, os
        logging.basicConfig(level=logging.WARNING)
        if os.geteuid() == 0:
            os.setgid(65534); os.setuid(65534)
        from woundscan.drivers.priority import raise_priority, set_realtime
        print(raise_priority(-20, 'test'), set_realtime(10, 'test'))
    """
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(__file__)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False False"
    assert "cannot set scheduling priority" in r.stderr and "real-time priority 10 not permitted" in r.stderr


def test_a_spawned_worker_knows_it_is_one_while_it_imports_its_task():
    """The workers' module-level "drop priority before the heavy imports" blocks test this; with
    ``parent_process()`` alone it was False at import time, and they never ran."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    import spawn_probe
    from woundscan.drivers.priority import in_spawned_child

    assert not in_spawned_child() and not spawn_probe.AT_IMPORT
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        assert pool.submit(spawn_probe.probe).result(timeout=60) is True


def test_the_daemons_workers_leave_stop_signals_to_the_daemon():
    """Ctrl-C on the daemon's terminal (SIGINT) and a service manager's SIGTERM reach its whole
    process group: the NBV worker and the renderer ignore both (the daemon stops in order and ends
    them), and run below the daemon."""
    import multiprocessing as mp
    import signal
    from concurrent.futures import ProcessPoolExecutor

    from woundscan.acquisition.station import compute
    from woundscan.mocks import sensor_process

    inits = {"nbv worker": (compute._worker_init, ()),
             "renderer": (sensor_process._init, ("no-such-scene", 0, None, None, None, None))}
    for what, (init, args) in inits.items():
        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=init, initargs=args) as pool:
            for sig in (signal.SIGINT, signal.SIGTERM):
                assert pool.submit(signal.getsignal, sig).result(timeout=60) == signal.SIG_IGN, (what, sig)
            assert pool.submit(os.getpriority, os.PRIO_PROCESS, 0).result(timeout=60) >= 10, what


def _ignored_signals(pid: int) -> set[int]:
    with open(f"/proc/{pid}/status") as f:
        mask = int(next(line for line in f if line.startswith("SigIgn:")).split()[1], 16)
    return {n for n in range(1, 65) if mask >> (n - 1) & 1}


def test_the_mcap_writer_and_the_benchs_estop_device_leave_stop_signals_to_the_daemon():
    import signal
    import time

    from woundscan.acquisition.recording import recorder as recorder_mod
    recorder_mod.prepare_writer_process(wait=True)
    proc = recorder_mod._spare[0]
    assert {signal.SIGINT, signal.SIGTERM} <= _ignored_signals(proc.pid)
    # a person running the simulated device by hand keeps Ctrl-C; the bench's (--managed) does not
    for managed, ignored in ((False, set()), (True, {signal.SIGINT, signal.SIGTERM})):
        p = subprocess.Popen([sys.executable, "-m", "woundscan.mocks.estop_sim", *(["--managed"] if managed else [])],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             cwd=os.path.dirname(os.path.dirname(__file__)))
        try:
            assert p.stdout.readline().startswith("PORT ")
            time.sleep(0.05)
            assert _ignored_signals(p.pid) & {signal.SIGINT, signal.SIGTERM} == ignored, managed
        finally:
            p.stdin.write("quit\n")
            p.stdin.flush()
            assert p.wait(10) == 0
