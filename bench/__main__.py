"""Run every benchmark module in this folder (``make bench``)."""

import importlib
import pkgutil
import sys
from pathlib import Path

for info in sorted(pkgutil.iter_modules([str(Path(__file__).parent)]), key=lambda i: i.name):
    if info.name.startswith("bench_"):
        print(f"\n=== bench.{info.name} ===", flush=True)
        mod = importlib.import_module(f"bench.{info.name}")
        rc = mod.main([]) if hasattr(mod, "main") else 0
        if rc:
            sys.exit(rc)
