"""The simulated bench: the one place product code reaches ``woundscan.mocks`` (import contract
``no-mocks-in-product``). ``bench`` wires the simulators into a station, ``config`` is the station
file's ``[sim]`` section, ``timing`` the time scales its limits sustain, ``evaluate`` the fused
cloud against the phantom's truth, ``nbv_eval`` the planner on the bench."""
