"""Issue 20: two scans of seymour-stage4 from two bed placements (0.15 m, 20° about the vertical),
each seeing one side, merged on the periwound skin: registration error on the skin, coverage, the
merged bundle analysed; a wrong pair refused with its residual."""

from __future__ import annotations

import json

import numpy as np
import pytest

from woundscan.mocks.phantoms.visits import placement, scene_cloud, write_visit_bundle
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.merge import merge

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
NAME = "seymour-stage4"


def _coverage(points_m, samples_m, radius_mm=1.0):
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points_m * 1e3).query(samples_m * 1e3)
    return float(np.mean(d <= radius_mm))


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    import open3d as o3d

    from woundscan.mocks import phantoms

    root = tmp_path_factory.mktemp("merge")
    s = phantoms.build_phantom(NAME)
    gt = s.ground_truth
    c, n = np.array(gt["wound_center_base"]), np.array(gt["wound_normal_base"])
    radius = float(np.linalg.norm(np.array(gt["rim_base"]) - c, axis=1).max() * 1e3 + 40.0)
    moved = placement(20.0, [0.15, 0.0, 0.0], c)
    view = lambda i: {"index": i, "T_base_flange": np.eye(4).tolist(), "T_base_scanner": np.eye(4).tolist(),  # noqa: E731
                      "files": {}}
    a = scene_cloud(s, None, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4, tilt_deg=40,
                    directions=("+e1", "+e2"))
    b = scene_cloud(s, moved, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4, tilt_deg=40,
                    directions=("-e1", "-e2"))
    pa = write_visit_bundle(root / "a", "scan-a", a[0], a[1], a[2], a[4], gt, views=[view(0), view(1)])
    pb = write_visit_bundle(root / "b", "scan-b", b[0], b[1], b[2], b[4], gt, views=[view(0)])
    leg = phantoms.build_phantom("vinnie-venous-large")
    g2 = leg.ground_truth
    o = scene_cloud(leg, None, center_base=g2["wound_center_base"], normal_base=g2["wound_normal_base"],
                    radius_mm=70.0, spacing_mm=0.4)
    po = write_visit_bundle(root / "other", "scan-other", o[0], o[1], o[2], o[4], g2)
    # the true wound surface, densely sampled (reference placement)
    tri = s.target_triangle_mask()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(s.vertices_base()),
                                     o3d.utility.Vector3iVector(s.triangles[tri]))
    samples = np.asarray(mesh.sample_points_uniformly(200_000).points)
    return {"a": pa, "b": pb, "other": po, "moved": moved, "samples": samples, "root": root,
            "cloud_a": a[0], "cloud_b": b[0]}


def test_merge_two_placements(scans):
    out = scans["root"] / "merged"
    m = merge([scans["a"], scans["b"]], out)
    src = m["sources"][1]
    T = np.asarray(src["T_reference_source"])
    T_true = np.linalg.inv(scans["moved"])
    from woundscan.analysis.bundle_io import load_bundle

    b = load_bundle(scans["b"])
    skin = b.points[b.wound_label == 0]
    err = np.linalg.norm((skin @ T[:3, :3].T + T[:3, 3]) - (skin @ T_true[:3, :3].T + T_true[:3, 3]), axis=1) * 1e3
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms <= 0.3, (rms, src["registration"])
    merged = load_bundle(out)
    assert merged.format_version == 2
    samples = scans["samples"]
    cov_a = _coverage(scans["cloud_a"], samples)
    cov_b = _coverage(scans["cloud_b"] @ T_true[:3, :3].T + T_true[:3, 3], samples)
    cov_m = _coverage(merged.points, samples)
    assert cov_m >= max(cov_a, cov_b), (cov_a, cov_b, cov_m)
    assert cov_m >= max(cov_a, cov_b) + 0.01, (cov_a, cov_b, cov_m)  # the other scan adds surface
    man = json.loads((out / "manifest.json").read_text())
    assert [v["index"] for v in man["views"]] == [0, 1, 2]
    assert man["views"][2]["merged_from"] == {"source": 1, "scan_id": "scan-b", "index": 0}
    assert np.allclose(man["views"][2]["T_base_scanner"], T)
    assert man["merge"]["sources"][1]["registration"]["skin_rms_mm"] < 0.6
    # the analysis runs on the merged bundle
    from woundscan.analysis.run import analyze

    a = analyze(out)
    truth = man["sim"]["ground_truth"]
    assert abs(a.document["measurements"]["area_mm2"]["value"] / truth["area_mm2"] - 1) < 0.05


def test_wrong_pair_refused(scans, tmp_path):
    with pytest.raises(AnalysisError, match=r"do not show the same wound.*median distance \d"):
        merge([scans["a"], scans["other"]], tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_merge_bad_input(scans, tmp_path):
    with pytest.raises(AnalysisError, match="at least two"):
        merge([scans["a"]], tmp_path / "x")
    with pytest.raises(AnalysisError, match="exists"):
        merge([scans["a"], scans["b"]], scans["a"])
