"""Suite-wide fixtures: every test fails if it leaks asyncio tasks or Python threads (ophyd-async style)."""

from __future__ import annotations

import asyncio
import os
import re
import threading
import time
from pathlib import Path

import pytest

# Deterministic numerics: Open3D / BLAS thread pools otherwise make registration results depend on
# scheduling. Tests that need parallelism opt in explicitly.
os.environ.setdefault("OMP_NUM_THREADS", "2")

# Daemon threads that libraries start once per process and keep on purpose (not leaks of the test).
_PERSISTENT_THREAD_PREFIXES = ("asyncio_", "ThreadPoolExecutor-0_", "grpc", "pydevd", "Dummy-", "zenoh")
# The one non-daemon thread a test may leave: a worker of the event loop's default executor
# (asyncio_N), which pytest-asyncio shuts down when it closes the loop, after this guard has run.
# Probed over the process tier: nothing else non-daemon with a library name outlived a test.
_LOOP_EXECUTOR_WORKER = re.compile(r"asyncio_\d+")


def _exempt(t: threading.Thread) -> bool:
    if t.daemon:
        return t.name.startswith(_PERSISTENT_THREAD_PREFIXES)
    target = getattr(t, "_target", None)
    return (bool(_LOOP_EXECUTOR_WORKER.fullmatch(t.name)) and getattr(target, "__module__", "") == "concurrent.futures.thread")


def _live_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.is_alive() and t is not threading.main_thread()}


@pytest.fixture(autouse=True)
def fail_on_leaked_threads(request):
    before = _live_threads()
    yield
    if request.node.get_closest_marker("allow_thread_leak"):
        return
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in _live_threads() - before if not _exempt(t)]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked, f"test leaked threads: {[t.name for t in leaked]}"


@pytest.fixture(autouse=True)
async def fail_on_leaked_tasks():
    yield
    me = asyncio.current_task()
    # give cancelled tasks one loop turn to finish
    await asyncio.sleep(0)
    leaked = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
    for t in leaked:
        t.cancel()
    assert not leaked, f"test leaked asyncio tasks: {[t.get_coro() for t in leaked]}"


def pytest_configure(config):
    config.addinivalue_line("markers", "allow_thread_leak: the test deliberately leaves a thread running")


# Tiers (pyproject markers): `pytest -m "unit and not slow"` is the fast in-process tier, `-m process` adds real
# child processes and sockets on loopback, `-m e2e` runs whole scans, daemons and CLIs. A test module
# not named here is unit; a test may also carry its own tier marker.
_E2E_MODULES = {"test_e2e_scan", "test_e2e_daemon", "test_fault_matrix", "test_fault_matrix_process", "test_calibrate",
                "test_nbv_eval", "test_sim_cli", "test_devices", "test_hardware_station", "test_sim_time_scale",
                "test_scan_budget_live"}
_PROCESS_MODULES = {"test_arm_kortex", "test_arm_service", "test_arm_integration", "test_bus", "test_bus_frames",
                    "test_router_acl", "test_vision_drivers", "test_compute_shm", "test_priority", "test_estop",
                    "test_recorder", "test_safety_integration", "test_pki", "test_foxglove_bridge", "test_monitor",
                    "test_packaging", "test_static_checks", "test_test_guards", "test_kortex_double", "test_arm_link",
                    "test_handoff", "test_report_browser"}
# unit modules whose tests take seconds each (search-based property tests, whole-bundle analyses):
# `pytest -m "unit and not slow"` is the tier to run on every edit
_SLOW_MODULES = {"test_safety_gate_property", "test_analysis", "test_compare", "test_series", "test_merge",
                 "test_nbv_eval_repro", "test_analysis_eval"}
_TIERS = ("unit", "process", "e2e")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if any(item.get_closest_marker(t) for t in _TIERS):
            continue
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        tier = "e2e" if module in _E2E_MODULES else "process" if module in _PROCESS_MODULES else "unit"
        item.add_marker(getattr(pytest.mark, tier))
        if module in _SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


# The shared 2-core CI host runs many processes at once; under that load the product's timing limits
# (50 ms loop lag, 100 ms state age, e-stop heartbeat and arm watchdog) trip on scheduling noise
# alone (stalls of 100–250 ms were seen with the whole suite running). End-to-end scans check the
# scan, not those limits — the safety tests inject each fault against the real thresholds. The
# relaxed values are the repository's bench.toml (what `make sim` uses); product defaults are
# unchanged.
E2E_TIMING = (Path(__file__).resolve().parents[1] / "bench.toml").read_text()


@pytest.fixture
def e2e_timing_config(tmp_path):
    p = tmp_path / "e2e.toml"
    p.write_text(E2E_TIMING)
    return p


@pytest.fixture
def arm_socket():
    """``unix:<dir>/arm.sock`` in a fresh owner-only directory (short: a socket path has 107 bytes)."""
    import shutil
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp(prefix="ws-arm-"))
    yield f"unix:{d / 'arm.sock'}"
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def kin():
    """The nominal Gen3 model (a module's tests share one: building it loads the URDF)."""
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics

    return Gen3Kinematics()


@pytest.fixture(scope="module")
def gate(kin):
    """The product's gate with default limits over the bench's obstacles."""
    from woundscan.drivers.kinova.collision import CollisionModel, bench_obstacles
    from woundscan.safety.gate import TrajectoryGate
    from woundscan.safety.limits import SafetyConfig

    return TrajectoryGate(SafetyConfig(), kin, CollisionModel(kin, bench_obstacles()))
