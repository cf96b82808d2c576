"""Reproducible evaluation (issue 19.6): the same nbv-eval twice gives the same table, baselines
included, and a view's IK answer does not depend on the queries that ran before it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.acquisition.simbench.nbv_eval import EvalConfig, format_table, reports_to_json, run_eval
from woundscan.core.transforms import look_at
from woundscan.core.types import default_calibration
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.nbv.planner import PlannerConfig


def _views(rng, n):
    out = []
    for _ in range(n):
        target = np.array([0.6, 0.0, 0.05]) + rng.normal(size=3) * [0.05, 0.1, 0.02]
        eye = target + np.array([rng.normal() * 0.2, rng.normal() * 0.2, 0.6])
        out.append(look_at(eye, target))
    return out


def test_an_ik_answer_does_not_depend_on_the_queries_before_it():
    # random restarts drawn from a stream shared by every query made an answer depend on how many
    # queries ran first (nbv-eval's baselines changed with the planner's history)
    views = _views(np.random.default_rng(4), 12)
    fresh = Gen3Kinematics(default_calibration())
    first = [fresh.solve_view(T, remember=False) for T in views]
    busy = Gen3Kinematics(default_calibration())
    for T in _views(np.random.default_rng(5), 20):  # other work first
        busy.solve_view(T, remember=False)
    again = [busy.solve_view(T, remember=False) for T in views]
    assert any(r.seeds_tried > 1 for r in first)  # the random restarts were really used
    for a, b in zip(first, again):
        assert a.success == b.success and np.array_equal(a.q, b.q)


def _figures(obj):
    """The report without its timings (the one thing that may differ between runs)."""
    if isinstance(obj, dict):
        return {k: _figures(v) for k, v in obj.items()
                if not (k.endswith("_s") or "time" in k or k in ("timings", "plan_times"))}
    if isinstance(obj, list):
        return [_figures(v) for v in obj]
    return obj


def _close(a, b, path="") -> None:
    # Open3D's multi-threaded ICP sums in thread order: poses agree to ~1e-12, not bit for bit
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-7, abs_tol=1e-9), (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.timeout(400)
def test_two_runs_of_a_small_eval_print_the_same_table_baselines_included():
    cfg = EvalConfig(reference_directions=8, reference_standoffs_m=(0.65,), planner=PlannerConfig(max_views=2),
                     random_views=2)
    runs = [run_eval(["vinnie-venous-small"], cfg, log=lambda m: None) for _ in range(2)]
    assert [m.method for m in runs[0][0].methods] == ["nbv", "hemisphere21", "random"]
    assert format_table(runs[0]) == format_table(runs[1])
    _close(_figures(reports_to_json(runs[0], cfg)), _figures(reports_to_json(runs[1], cfg)))
    # a baseline's figures do not depend on what ran before it: the hemisphere after a 1-view NBV
    # run is the hemisphere after the 2-view one
    one = run_eval(["vinnie-venous-small"], cfg.model_copy(update={"planner": PlannerConfig(max_views=1),
                                                                   "baseline_methods": ("hemisphere21",)}),
                   log=lambda m: None)
    h2, h1 = runs[0][0].methods[1], one[0].methods[1]
    assert h1.method == h2.method == "hemisphere21"
    assert [s.q for s in h1.scans] == [s.q for s in h2.scans]
    _close(_figures(reports_to_json(one, cfg))["scenes"][0]["methods"][1],
           _figures(reports_to_json(runs[0], cfg))["scenes"][0]["methods"][1])
