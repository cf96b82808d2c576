"""The rim refined on the geometry (issue 17, the end-to-end accuracy shortfall).

Analytic shapes whose colour label is deliberately eroded or dilated by 1.5 mm — a detector's mask
that misses the lip, as the simulated bench's colour-to-depth registration makes it: the refined rim
must land on the true lip (within 0.3 mm), where the colour-only baseline stays 1.5 mm off. On a
shallow edge the geometry shows no lip: the colour label must win, and the uncertainty must own
the colour label's error.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from analysis_shapes import (Shape, ellipsoidal_bowl_on_cylinder, fused_cloud, spherical_cap_dent, to_shape_mm,
                             write_cloud_bundle)
from woundscan.analysis.bundle_io import load_bundle
from woundscan.analysis.measure import MeasureParams, Result, measure
from woundscan.analysis.run import analyze

GROW_MM = 1.5
GEO = MeasureParams(boundary="geometry")


def _offset_bundle(tmp_path, shape: Shape, label_inside, name: str):
    P, N, T, W = fused_cloud(shape, label_inside=label_inside)
    return write_cloud_bundle(tmp_path / name, name, P, N, T, W, shape.truth)


def _rim_shape_xy(r: Result) -> np.ndarray:
    return to_shape_mm(r.frame.to_base(r.rim) / 1e3)[:, :2]


def _ellipse_distance(xy: np.ndarray, a: float, b: float) -> np.ndarray:
    """Signed distance (mm, + outside) from points to the ellipse x²/a² + y²/b² = 1 (dense polyline)."""
    t = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    e = np.column_stack([a * np.cos(t), b * np.sin(t)])
    d = np.min(np.linalg.norm(xy[:, None, :] - e[None, :, :], axis=2), axis=1)
    return np.where((xy[:, 0] / a) ** 2 + (xy[:, 1] / b) ** 2 < 1.0, -d, d)


CASES = {
    # a spherical-cap dent (43° wall at the lip) with the label eroded / dilated; an ellipsoidal bowl
    # in a leg's curved skin with the label dilated
    "cap eroded": (lambda: spherical_cap_dent(), -GROW_MM, (20.0, 20.0)),
    "cap dilated": (lambda: spherical_cap_dent(), +GROW_MM, (20.0, 20.0)),
    "bowl dilated": (lambda: ellipsoidal_bowl_on_cylinder(), +GROW_MM, (25.0, 15.0)),
}


@pytest.fixture(scope="module")
def offset_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("offset")
    out = {}
    for case, (make, grow, (a, b)) in CASES.items():
        shape = make()

        def label_inside(x, y, a=a, b=b, g=grow):
            return (x / (a + g)) ** 2 + (y / (b + g)) ** 2 < 1.0

        data = load_bundle(_offset_bundle(root, shape, label_inside, case.replace(" ", "-")))
        out[case] = (shape, (a, b), measure(data, GEO), measure(data, MeasureParams(boundary="colour")))
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_refined_rim_lands_on_the_true_lip(offset_results, case):
    shape, (a, b), refined, colour = offset_results[case]
    grow = CASES[case][1]
    d_ref = _ellipse_distance(_rim_shape_xy(refined), a, b)
    d_col = _ellipse_distance(_rim_shape_xy(colour), a, b)
    # the baseline sits where the label was put: 1.5 mm off the lip (the test can fail)
    assert abs(np.mean(d_col) - grow) < 0.4, np.mean(d_col)
    # the refined rim is on the lip: no bias, and every part of it close
    assert abs(np.mean(d_ref)) < 0.2, np.mean(d_ref)
    assert np.mean(np.abs(d_ref)) < 0.3, np.mean(np.abs(d_ref))
    assert np.percentile(np.abs(d_ref), 95) < 0.5, np.percentile(np.abs(d_ref), 95)
    # the measurement follows
    t = shape.truth
    assert abs(refined.values["perimeter_mm"] - t["perimeter_mm"]) / t["perimeter_mm"] < 0.01
    assert abs(refined.values["area_mm2"] - t["area_mm2"]) / t["area_mm2"] < 0.02
    assert abs(refined.values["volume_mm3"] - t["volume_mm3"]) / t["volume_mm3"] < 0.02
    info = refined.diagnostics["boundary_refinement"]
    # a 43° wall is 1.5-3 mm deep 1-3 mm inside the lip: weighted in part (full weight from 3 mm)
    assert info["geometric_share"] > 0.4
    assert info["mean_move_mm"] == pytest.approx(GROW_MM, abs=0.4)
    # the colour label's error, measured where the geometry shows the lip, is reported as such
    assert info["colour_error_mm"] == pytest.approx(GROW_MM, abs=0.4)
    assert np.sign(info["mean_signed_move_mm"]) == -np.sign(grow)


def test_shallow_edge_keeps_the_colour_label_and_owns_its_error(tmp_path):
    # a 0.6 mm deep dish (a flat venous ulcer): no wall to show the lip; the label dilated by 1.5 mm
    shape = spherical_cap_dent(a=20.0, d=0.6)

    def label_inside(x, y):
        return x * x + y * y < (20.0 + GROW_MM) ** 2

    data = load_bundle(_offset_bundle(tmp_path, shape, label_inside, "shallow"))
    refined = measure(data, GEO)
    colour = measure(data, MeasureParams(boundary="colour"))
    info = refined.diagnostics["boundary_refinement"]
    # the colour prior wins: the rim does not wander off to a 'lip' the noise-free dish does not have
    assert info["geometric_share"] < 0.1, info
    # (the stiff contour smooths the label's voxel wiggles a little, it does not shift it)
    assert abs(info["mean_signed_move_mm"]) < 0.1 and info["max_move_mm"] < 0.5, info
    assert refined.values["area_mm2"] == pytest.approx(colour.values["area_mm2"], rel=0.005)
    # ... and the uncertainty says the colour label was not checked: the 1.5 mm dilation's area error
    # lies within 3 sigma (the colour-only baseline claims a voxel's placement error and does not)
    err = abs(refined.values["area_mm2"] - shape.truth["area_mm2"])
    assert err <= 3 * refined.uncertainty["area_mm2"], (err, refined.uncertainty["area_mm2"])
    assert err > 3 * colour.uncertainty["area_mm2"]


def test_exact_labels_are_left_where_they_are(tmp_path):
    shape = spherical_cap_dent()
    data = load_bundle(_offset_bundle(tmp_path, shape, None, "exact"))
    info = measure(data, GEO).diagnostics["boundary_refinement"]
    assert info["mean_move_mm"] < 0.3 and info["geometric_share"] > 0.4


def test_measurements_json_reports_the_refinement(tmp_path):
    shape = spherical_cap_dent()

    def label_inside(x, y):
        return x * x + y * y < (20.0 - GROW_MM) ** 2

    bundle = _offset_bundle(tmp_path, shape, label_inside, "report")
    doc = json.loads((analyze(bundle, params=GEO).out_dir / "measurements.json").read_text())
    ref = doc["boundary_refinement"]
    assert ref["method"] == "geometry"
    assert ref["mean_move_mm"] == pytest.approx(GROW_MM, abs=0.4) and ref["max_move_mm"] >= ref["mean_move_mm"]
    assert set(ref["colour_only"]) >= {"perimeter_mm", "area_mm2", "volume_mm3"}
    assert doc["method"]["boundary"] == "geometry"
    # the colour-only baseline says so
    base = analyze(bundle, tmp_path / "colour", params=MeasureParams(boundary="colour")).document
    assert base["boundary_refinement"]["method"] == "colour"
    assert base["measurements"]["area_mm2"]["value"] < doc["measurements"]["area_mm2"]["value"]
