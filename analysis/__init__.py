"""Offline wound analysis (DESIGN.md "Analysis output"): reads a handoff bundle from disk only —
never the daemon or the simulator — and measures perimeter, area, volume, depth, length, width and
tissue composition, with uncertainties and quality flags; writes ``BUNDLE/analysis/``.

It may import ``woundscan.core`` and nothing else of woundscan (an import-linter contract): a
bundle is a set of standard files, and the analysis is the proof that a reader needs no scanner code.
"""
