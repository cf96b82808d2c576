"""The simulated bench: the one place product code reaches ``woundscan.mocks`` (import contract
``no-mocks-in-product``). ``bench`` wires the simulators into a station, ``config`` is the station
file's ``[sim]`` section, ``nbv_eval`` evaluates the planner on the bench."""
