"""Pure next-best-view algorithms (no I/O): registration and fusion, point classes, hypotheses,
scoring, visibility, reachability, the planner and coverage metrics. Imports ``core`` and
``drivers`` (kinematics, collision), never ``safety``, ``mocks`` or ``acquisition``."""
