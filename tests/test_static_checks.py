"""The habits CI keeps: ruff and mypy pass at the strictness pyproject.toml sets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def test_ruff_is_clean():
    r = subprocess.run([str(BIN / "ruff"), "check", "--no-cache", "."], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-1000:]


def test_mypy_is_clean():
    r = subprocess.run([sys.executable, "-m", "mypy", "-p", "woundscan", "--cache-dir", "/dev/null"], cwd=REPO,
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-1000:]
    assert "Success: no issues found" in r.stdout
