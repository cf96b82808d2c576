"""The simulated bedside bench: phantoms and scene files, PhoXi and vision-module simulators,
the sim world, the simulated Gen3 arm backend and the serial e-stop device simulator.

Shipped with the package (``woundscan scan --sim`` is the default), imported only by the bench
wiring and by tests — never by ``drivers``, ``nbv`` or ``safety``.
"""
