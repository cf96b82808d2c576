"""The NBV evaluation harness on one small phantom (few views, coarse reference) and its CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from woundscan.acquisition.cli import main as cli_main
from woundscan.acquisition.simbench.nbv_eval import EvalConfig, format_table, reports_to_json, run_eval
from woundscan.nbv.planner import PlannerConfig


@pytest.fixture(scope="module")
def report():
    cfg = EvalConfig(reference_directions=12, reference_standoffs_m=(0.55, 0.7), planner=PlannerConfig(max_views=2),
                     baseline_methods=("random",), random_views=1)
    reps = run_eval(["vinnie-venous-small"], cfg, log=lambda msg: None)
    return cfg, reps[0]


def test_harness_runs_nbv_and_a_baseline_on_the_sim_bench(report):
    cfg, r = report
    assert r.scene == "vinnie-venous-small" and r.seed_view_count == 1
    assert [m.method for m in r.methods] == ["nbv", "random"]
    assert 0 < r.reference_poses_reachable < r.reference_poses_total == 12 * 2
    assert 0.9 <= r.reachable_visible_share <= 1.0  # a flat ulcer: nearly everything is visible
    nbv, rnd = r.methods
    assert 1 <= nbv.metrics.views <= 2 and rnd.metrics.views == 1
    assert nbv.stop_reason in ("view_budget", "no_hypotheses", "none_reachable", "all_too_similar")
    for m in r.methods:
        assert all(s.accepted for s in m.scans)
        a, al = m.metrics.absolute, m.metrics.aligned
        assert 0.0 <= a.coverage["0.5"] <= a.coverage["1"] <= a.coverage["2"] <= 1.0
        assert al.coverage_of_reachable["1"] >= 0.9  # one scan of a flat ulcer covers it
        assert al.accuracy_rms_mm < 0.5
        # the injected 1 mm / 0.2 deg calibration error shows as the registered pose's error vs truth
        assert all(0.2 < s.true_pose_error_mm < 6.0 for s in m.scans)
        assert m.metrics.alignment_mm < 6.0
        assert len(m.coverage_curve_1mm) == len(m.rv_curve_1mm) == len(m.rv_curve_1mm_aligned) == m.metrics.views
        # the curves' last point is the final model the metrics are taken on
        assert math.isclose(m.rv_curve_1mm[-1], a.coverage_of_reachable["1"], abs_tol=1e-12)
        assert math.isclose(m.rv_curve_1mm_aligned[-1], al.coverage_of_reachable["1"], abs_tol=1e-9)
    assert nbv.plan_time_per_iter_s is not None and nbv.plan_time_per_iter_s > 0
    # poses went through the kinematic model: every scan has a 7-joint solution
    assert all(len(s.q) == 7 and np.all(np.isfinite(s.q)) for s in nbv.scans)
    assert nbv.scans[0].kind == "initial"
    # two views: too few for the hand-eye estimate, and the reason is reported
    assert nbv.extra["hand_eye_applied"] is False and "needs 4" in nbv.extra["anchor_reason"]


def test_table_and_json_carry_the_figures(report):
    cfg, r = report
    table = format_table([r])
    lines = table.splitlines()
    assert lines[0].split()[:4] == ["scene", "method", "views", "seed"]
    row = next(line for line in lines if line.startswith("vinnie-venous-small") and " nbv " in line)
    assert row.split()[2] == str(r.methods[0].metrics.views) and row.split()[3] == "1"
    # the seed needed one view for this ulcer: @seed is what the first view alone covered
    at_seed = row.split("|")[2].split()
    assert at_seed == [f"{r.methods[0].rv_curve_1mm[0]:.1%}", f"{r.methods[0].rv_curve_1mm_aligned[0]:.1%}"]
    d = json.loads(json.dumps(reports_to_json([r], cfg)))
    m = d["scenes"][0]["methods"][0]
    assert m["method"] == "nbv"
    assert math.isclose(m["metrics"]["aligned"]["coverage"]["1"], r.methods[0].metrics.aligned.coverage["1"])
    assert d["config"]["planner"]["max_views"] == 2


def test_oracle_covers_the_reachable_visible_surface_from_the_dense_views(report):
    cfg, r = report
    nbv = r.methods[0]
    assert r.oracle["dense_views"] == r.reference_poses_reachable
    for name in ("free", "fair"):
        o = r.oracle[name]
        curve = o["curve"]
        assert len(curve) == 20 and all(0.0 <= a <= b <= 1.0 for a, b in zip(curve[:-1], curve[1:]))
        # greedy goes on until every RV sample is seen: the curve ends at 1 once it has enough views
        assert o["views_to_all"] is not None and (o["views_to_all"] > 20 or curve[o["views_to_all"] - 1] == 1.0)
        k = o["views_to_98"]  # the fewest views reaching 98 %: k reach it, k - 1 do not
        assert 1 <= k <= o["views_to_all"]
        if k <= 20:
            assert curve[k - 1] >= 0.98 and (k == 1 or curve[k - 2] < 0.98), (k, curve)
        gains = [p["gain"] for p in o["picks"]]
        assert sum(gains) <= r.oracle["rv_samples"] and all(g > 0 for g in gains[1:])
        assert all(0.4 < p["standoff_m"] < 1.1 and 0.0 <= p["polar_deg"] <= 90.0 for p in o["picks"])
    free, fair = r.oracle["free"], r.oracle["fair"]
    # the fair cover starts from the planner's own first view: its first share is what that view can see
    assert fair["picks"][0]["row"] == -1 and free["picks"][0]["row"] >= 0
    assert fair["curve"][0] == pytest.approx(nbv.extra["rv_visible_curve"][0], abs=1e-12)
    assert free["curve"][0] >= max(fair["curve"][0] - 0.05, 0.0)  # the best dense view is about as good
    assert len(nbv.extra["view_geometry"]) == nbv.metrics.views
    # the table's or@seed is the fair cover after the seed's view count (1 for this ulcer)
    row = next(line for line in format_table([r]).splitlines() if line.startswith("vinnie-venous-small") and " nbv " in line)
    assert row.split("|")[3].split() == [f"{fair['curve'][0]:.1%}", str(fair["views_to_98"])]
    assert r.oracle_at(1) == fair["curve"][0] and r.oracle_at(1, "free") == free["curve"][0]


def test_cli_rejects_an_unknown_scene_in_one_line(capsys):
    rc = cli_main(["nbv-eval", "--scene", "no-such-wound", "--no-baselines", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "no-such-wound" in err[0] and "nbv-eval" in err[0]


def test_cli_validates_its_numbers(capsys):
    rc = cli_main(["nbv-eval", "--max-views", "0", "--no-baselines", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "max_views" in err


def test_cli_planner_overrides_are_validated_fields(capsys, monkeypatch):
    import woundscan.acquisition.simbench.nbv_eval as ev

    seen = {}

    def fake_run_eval(scenes, cfg, log):
        seen["cfg"] = cfg
        return []

    monkeypatch.setattr(ev, "run_eval", fake_run_eval)
    rc = cli_main(["nbv-eval", "--scene", "x", "--no-baselines", "--quiet", "--planner", "step_radius_m=0",
                   "--planner", 'reachability={"max_ik_calls": 50}'])
    assert rc == 0
    p = seen["cfg"].planner
    assert p.step_radius_m == 0.0 and p.reachability.max_ik_calls == 50 and p.max_views == PlannerConfig().max_views
    for bad, word in (("nosuch=1", "nosuch"), ("step_radius_m=abc", "JSON"), ("step_radius_m=1", "step_radius_m"),
                      ("novalue", "FIELD=VALUE")):
        rc = cli_main(["nbv-eval", "--scene", "x", "--no-baselines", "--quiet", "--planner", bad])
        err = capsys.readouterr().err
        assert rc == 1 and word in err, (bad, err)


def test_cli_eval_overrides_set_the_bench_errors_and_are_validated(capsys, monkeypatch):
    import woundscan.acquisition.simbench.nbv_eval as ev

    seen = {}
    monkeypatch.setattr(ev, "run_eval", lambda scenes, cfg, log: seen.setdefault("cfg", cfg) and [])
    rc = cli_main(["nbv-eval", "--scene", "x", "--no-baselines", "--quiet", "--eval", "hand_eye_translation_m=0",
                   "--eval", "joint_offset_sigma_deg=0.05", "--planner", "step_radius_m=0"])
    assert rc == 0
    c = seen["cfg"]
    assert c.hand_eye_translation_m == 0.0 and c.joint_offset_sigma_deg == 0.05
    assert c.hand_eye_rotation_deg == ev.EvalConfig().hand_eye_rotation_deg and c.planner.step_radius_m == 0.0
    for bad, word in (("nosuch=1", "nosuch"), ("hand_eye_rotation_deg=-1", "hand_eye_rotation_deg"),
                      ("planner={}", "--planner"), ("seed", "FIELD=VALUE")):
        rc = cli_main(["nbv-eval", "--scene", "x", "--no-baselines", "--quiet", "--eval", bad])
        err = capsys.readouterr().err
        assert rc == 1 and word in err and len(err.strip().splitlines()) == 1, (bad, err)
