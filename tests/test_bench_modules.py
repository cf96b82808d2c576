"""`make bench` (bench/__main__.py) calls every bench module's ``main([])``: each must take argv and
return an exit code, or the run stops at the first that does not."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.parametrize("name", sorted(i.name for i in pkgutil.iter_modules([str(BENCH)]) if i.name.startswith("bench_")))
def test_bench_main_takes_argv(name):
    mod = importlib.import_module(f"bench.{name}")
    sig = inspect.signature(mod.main)
    params = list(sig.parameters.values())
    assert len(params) >= 1 and params[0].kind in (params[0].POSITIONAL_ONLY, params[0].POSITIONAL_OR_KEYWORD), \
        f"bench.{name}.main{sig}: make bench calls main([])"
    assert sig.return_annotation in ("int", int), f"bench.{name}.main{sig}: return an exit code"
