"""Issue 20: two visits of a healing phantom, the patient placed differently (0.15 m, 20° about the
vertical); the comparison's changes against the phantoms' truth; bad pairs refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from woundscan.mocks.phantoms.visits import placement, scene_cloud, true_height_map, write_visit_bundle
from woundscan.analysis.compare import compare, write_comparison
from woundscan.analysis.errors import AnalysisError

NAME = "seymour-stage4"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def visits(tmp_path_factory):
    from woundscan.mocks import phantoms
    from woundscan.mocks.phantoms.healing import HEALING_VARIANTS, build_healed_phantom

    root = tmp_path_factory.mktemp("visits")
    s0 = phantoms.build_phantom(NAME)
    gt = s0.ground_truth
    c, n = np.array(gt["wound_center_base"]), np.array(gt["wound_normal_base"])
    radius = float(np.linalg.norm(np.array(gt["rim_base"]) - c, axis=1).max() * 1e3 + 40.0)
    moved = placement(20.0, [0.15, 0.0, 0.0], c)
    size, depth, necr = HEALING_VARIANTS["smaller"]
    scenes = {"old": (s0, np.eye(4)), "healed": (build_healed_phantom(NAME, size=size, depth=depth), moved),
              "necrosis": (build_healed_phantom(NAME, size=1.0, depth=1.0, necrosis=HEALING_VARIANTS["necrosis"][2]),
                           moved)}
    out = {}
    for tag, (s, T) in scenes.items():
        P, N, L, _, C = scene_cloud(s, T, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4)
        out[tag] = write_visit_bundle(root / tag, f"visit-{tag}", P, N, L, C, s.ground_truth)
    leg = phantoms.build_phantom("vinnie-venous-large")
    g2 = leg.ground_truth
    P, N, L, _, C = scene_cloud(leg, None, center_base=g2["wound_center_base"], normal_base=g2["wound_normal_base"],
                                radius_mm=70.0, spacing_mm=0.4)
    out["other"] = write_visit_bundle(root / "other", "visit-other", P, N, L, C, leg.ground_truth)
    return out, scenes


@pytest.fixture(scope="module")
def healed(visits):
    paths, _ = visits
    return compare(paths["old"], paths["healed"], wound_id="W-0042")


def test_healed_pair_changes_match_truth(healed, visits, tmp_path):
    d = healed.document
    sim = d["sim_comparison"]
    assert abs(sim["area_mm2"]["error_points"]) <= 2.0, sim
    assert abs(sim["volume_mm3"]["error_points"]) <= 4.0, sim
    assert d["area_reduction_pct"] == pytest.approx(-d["changes"]["area_mm2"]["change_pct"])
    assert d["area_reduction_pct"] > 30
    # the registration found the patient's move on the skin
    T_true = np.linalg.inv(visits[1]["healed"][1])
    P = healed.new.data.points[healed.new.data.wound_label == 0]
    err = np.linalg.norm((P @ healed.registration.T[:3, :3].T + healed.registration.T[:3, 3])
                         - (P @ T_true[:3, :3].T + T_true[:3, 3]), axis=1) * 1e3
    assert np.sqrt(np.mean(err ** 2)) <= 0.3
    # the signed depth-change map against the two true surfaces
    g = healed.grid
    s_old, s_new = visits[1]["old"][0], visits[1]["healed"][0]
    ho = true_height_map(s_old, np.eye(4), g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
    hn = true_height_map(s_new, np.eye(4), g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
    ok = np.isfinite(g["change"]) & np.isfinite(ho) & np.isfinite(hn)
    assert ok.sum() > 0.6 * g["in_wound"].sum()
    rms = float(np.sqrt(np.mean((g["change"][ok] - (hn - ho)[ok]) ** 2)))
    assert rms <= 0.3, rms
    assert d["depth_change"]["filled_volume_mm3"] > 10 * d["depth_change"]["deepened_volume_mm3"]
    # written output: standard files, the wound id and no other identity
    out = write_comparison(healed, tmp_path / "cmp")
    assert {p.name for p in out.iterdir()} == {"comparison.json", "depth_change.npz", "depth_change.png",
                                               "comparison.html"}
    doc = json.loads((out / "comparison.json").read_text())
    assert doc["wound_id"] == "W-0042" and doc["format"] == "woundscan-comparison"
    assert np.load(out / "depth_change.npz")["change"].shape == g["change"].shape


def test_new_necrosis_is_reported(visits):
    paths, scenes = visits
    c = compare(paths["old"], paths["necrosis"])
    t = c.document["tissue_change"]["necrosis"]
    truth = (scenes["necrosis"][0].ground_truth["tissue_area_fraction"]["necrosis"]
             - scenes["old"][0].ground_truth["tissue_area_fraction"]["necrosis"]) * 100
    assert t["change_points"] == pytest.approx(truth, abs=5.0), (t, truth)
    assert abs(c.document["changes"]["area_mm2"]["change_pct"]) < 2.0


def test_wrong_pair_is_refused_with_the_residual(visits):
    paths, _ = visits
    with pytest.raises(AnalysisError, match=r"do not show the same wound.*median distance \d"):
        compare(paths["old"], paths["other"])


def test_bad_input_one_clear_error(visits, tmp_path):
    paths, _ = visits
    with pytest.raises(AnalysisError, match="the same bundle twice"):
        compare(paths["old"], paths["old"])
    with pytest.raises(AnalysisError, match="opaque identifier"):
        compare(paths["old"], paths["healed"], wound_id="Jane Doe bed 4")
    # a bundle of another format version
    import shutil
    v1 = shutil.copytree(paths["healed"], tmp_path / "v1")
    m = json.loads((v1 / "manifest.json").read_text())
    m["format_version"] = 1
    (v1 / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(AnalysisError, match="one format version"):
        compare(paths["old"], v1)
    # a bundle with no wound
    nowound = shutil.copytree(paths["healed"], tmp_path / "nowound")
    from plyfile import PlyData
    from plyfile import PlyElement
    with open(nowound / "cloud.ply", "rb") as f:
        v = np.array(PlyData.read(f)["vertex"].data)
    for k in ("label", "label_tight", "tissue"):
        v[k] = 0
    PlyData([PlyElement.describe(v, "vertex")], text=False).write(str(nowound / "cloud.ply"))
    with pytest.raises(AnalysisError, match="no wound points"):
        compare(paths["old"], nowound)
