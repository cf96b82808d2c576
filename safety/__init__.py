"""Safety layer: limits, keep-out zones, the trajectory gate, supervisor, watchdogs, e-stop device."""
