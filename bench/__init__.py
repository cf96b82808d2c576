"""Benchmarks. Never part of the pass/fail suite. Each prints ratios against a baseline measured in
the same run, because the machines here are shared and noisy. Run one: ``.venv/bin/python -m bench.NAME``."""
