"""Imported by a spawned worker while it unpickles its task (tests/test_priority.py)."""

from woundscan.drivers.priority import in_spawned_child

AT_IMPORT = in_spawned_child()


def probe() -> bool:
    return AT_IMPORT
