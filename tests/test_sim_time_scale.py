"""``[sim] time_scale`` against the timing limits (issue 15.5): the simulated arm server counts its
watchdog in sim seconds, the daemon keeps it alive in wall time, so a time scale that leaves the
watchdog shorter on the wall than the supervisor's loop-lag limit is refused at start, in one line."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from woundscan.acquisition.settings import load_config
from woundscan.acquisition.simbench.timing import check_time_scale, time_scale_budget
from woundscan.core.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_budget_of_the_product_limits():
    # 100 ms watchdog (sim) / 50 ms loop-lag limit (wall): time scale 2 leaves exactly 50 ms of wall time
    b = time_scale_budget(load_config(None, {"sim.time_scale": 10.0}))
    assert b.watchdog_s == pytest.approx(0.1) and b.loop_lag_limit_s == pytest.approx(0.05)
    assert b.max_time_scale == pytest.approx(2.0)
    assert b.watchdog_wall_s == pytest.approx(0.010) and b.keepalive_period_s == pytest.approx(0.002)
    assert not b.sustainable
    assert check_time_scale(load_config(None, {"sim.time_scale": 2.0})).sustainable
    with pytest.raises(ConfigError, match=r"time scale 2\.01 .*at most 2\)"):
        check_time_scale(load_config(None, {"sim.time_scale": 2.01}))


def test_budget_follows_the_configured_limits():
    # bench.toml (0.5 s watchdog and loop lag): 1x; the e2e tests' 1.5 s watchdog at 3x is the limit
    bench = REPO / "bench.toml"
    assert time_scale_budget(load_config(bench, {"sim.time_scale": 1.0})).max_time_scale == pytest.approx(1.0)
    b = time_scale_budget(load_config(bench, {"sim.time_scale": 3.0, "sim.arm_server.watchdog_timeout_s": 1.5}))
    assert b.max_time_scale == pytest.approx(3.0) and b.sustainable
    tight = load_config(None, {"sim.time_scale": 2.0, "supervisor.loop_lag_limit_s": 0.2})
    assert time_scale_budget(tight).max_time_scale == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="watchdog_timeout_s"):
        time_scale_budget(load_config(None, {"sim.arm_server.watchdog_timeout_s": 7.0}))


def test_cli_refuses_time_scale_10_in_one_line_before_starting():
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--sim", "--time-scale", "10",
                        "--quiet", "--out", "/nonexistent/never-written"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    elapsed = time.monotonic() - t0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1, r.stderr
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith("woundscan scan: error: time scale 10 ")
    # the numbers that decide it, and the two ways out
    for needle in ("at most 2)", "watchdog 100 ms", "10.0 ms of wall time", "keep-alive every 2.0 ms",
                   "50 ms event-loop lag", "--time-scale 2 or less", "watchdog_timeout_s to 0.5"):
        assert needle in line, (needle, line)
    # refused before the bench starts (the renderer alone takes ~9 s to come up)
    assert elapsed < 30, elapsed
    assert r.stdout == ""
