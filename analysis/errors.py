"""The analysis' one exception: every message names the bundle file (or field) that is wrong."""

from __future__ import annotations

from woundscan.core.errors import WoundscanError


class AnalysisError(WoundscanError):
    """The bundle cannot be analysed (missing or unreadable file, unsupported format, no wound).
    Nothing is written when this is raised."""
