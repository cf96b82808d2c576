"""Built-in phantoms: reference sizes, independent ground-truth checks, bench placement, what makes
scanning hard (undermining, glossy bed, curvature, neighbouring lesions), determinism."""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d
import pytest
import trimesh

from woundscan.core.transforms import check_T
from woundscan.mocks.phantoms import build_phantom, list_phantoms, phantom_geometry, phantom_names
from woundscan.mocks.scene import TARGET_WOUND_ID

NAMES = ["seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large", "vinnie-venous-small",
         "vinnie-neuropathic"]


def test_catalogue_lists_the_six_phantoms_with_seed_references():
    infos = {i.name: i for i in list_phantoms()}
    assert sorted(infos) == sorted(NAMES) and sorted(phantom_names()) == sorted(NAMES)
    assert infos["seymour-stage4"].reference == {"perimeter_mm": 334.9, "area_mm2": 7117.6, "volume_mm3": 100821.2}
    assert infos["seymour-stage3"].reference["volume_mm3"] == 21542.8
    assert infos["seymour-dehisced"].reference["perimeter_mm"] == 277.7
    assert infos["vinnie-venous-large"].reference["area_mm2"] == pytest.approx(1324, abs=1)
    assert infos["vinnie-venous-small"].reference["area_mm2"] == pytest.approx(699, abs=1)
    assert infos["vinnie-neuropathic"].reference["volume_mm3"] == pytest.approx(414, abs=1)
    assert {n: i.seed_view_count for n, i in infos.items()} == {
        "seymour-stage3": 4, "seymour-dehisced": 4, "seymour-stage4": 7, "vinnie-neuropathic": 4,
        "vinnie-venous-large": 2, "vinnie-venous-small": 1}
    for i in infos.values():
        assert i.description and i.body_part
    # the shallow venous ulcers state their depth
    assert "mm" in infos["vinnie-venous-large"].notes and "mm" in infos["vinnie-venous-small"].notes


@pytest.mark.parametrize("name", NAMES)
def test_ground_truth_matches_the_reference_within_5_percent(name):
    s = build_phantom(name)
    gt = s.ground_truth
    ref = {i.name: i for i in list_phantoms()}[name].reference
    checked = 0
    for key in ("perimeter_mm", "area_mm2", "volume_mm3"):
        assert gt[key] > 0
        if ref.get(key) is not None:
            assert gt[key] == pytest.approx(ref[key], rel=0.05), key
            checked += 1
    assert checked >= 2


def _wound_boundary_length(s) -> float:
    """Length of the edges between target-wound triangles and all other triangles (from the mesh alone)."""
    tgt = s.target_triangle_mask()
    t = s.triangles
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]).astype(np.int64)
    e.sort(axis=1)
    owner = np.tile(tgt, 3)
    keys = e[:, 0] * len(s.vertices) + e[:, 1]
    wound_keys = np.unique(keys[owner])
    other_keys = np.unique(keys[~owner])
    shared = np.intersect1d(wound_keys, other_keys)
    a, b = shared // len(s.vertices), shared % len(s.vertices)
    v = s.vertices_base()
    return float(np.linalg.norm(v[a] - v[b], axis=1).sum())


@pytest.mark.parametrize("name", NAMES)
def test_ground_truth_agrees_with_independent_measurements(name):
    s = build_phantom(name)
    g = phantom_geometry(name)
    gt = s.ground_truth
    # perimeter: the label boundary on the scene mesh
    assert _wound_boundary_length(s) * 1e3 == pytest.approx(gt["perimeter_mm"], rel=1e-6)
    # the stored rim polyline is that boundary, and the scene's rim vertices
    np.testing.assert_allclose(s.vertices_base()[g.rim_vertex_indices], g.rim_base, atol=1e-9)
    np.testing.assert_allclose(np.asarray(gt["rim_base"]), g.rim_base, atol=1e-12)
    # area: Open3D's surface area of the cap
    cap = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(g.cap_vertices_base),
                                    o3d.utility.Vector3iVector(g.cap_triangles.astype(np.int32)))
    assert cap.get_surface_area() * 1e6 == pytest.approx(gt["area_mm2"], rel=1e-6)
    # volume: trimesh on cap + the scene's own target-wound triangles, welded at the rim
    tgt = s.triangles[s.target_triangle_mask()]
    # scene wound triangles face out of the body (into the opening): flip them to bound the cavity
    wound = trimesh.Trimesh(s.vertices_base(), tgt[:, ::-1], process=False)
    wound.remove_unreferenced_vertices()
    capm = trimesh.Trimesh(g.cap_vertices_base, g.cap_triangles, process=False)
    closed = trimesh.util.concatenate([capm, wound])
    closed.merge_vertices(digits_vertex=9)
    assert closed.is_watertight and closed.is_winding_consistent
    assert closed.volume * 1e9 == pytest.approx(gt["volume_mm3"], rel=2e-3)
    # the cap spans exactly the rim
    assert capm.outline().length * 1e3 == pytest.approx(gt["perimeter_mm"], rel=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_mesh_is_valid_fine_and_placed_on_the_bench(name):
    s = build_phantom(name)
    m = s.to_o3d()
    assert m.is_edge_manifold(allow_boundary_edges=True)
    assert m.is_vertex_manifold()
    assert len(s.triangles) <= 1_500_000
    assert set(np.unique(s.labels)) >= {0, 1} and s.labels.max() <= 3
    check_T(s.T_base_scene)
    v = s.vertices_base()
    # mattress top at z = -0.30 m, the mesh covers the mattress around the body
    assert v[:, 2].min() == pytest.approx(-0.30, abs=1e-3)
    assert v[:, 0].min() == pytest.approx(0.15, abs=0.01) and v[:, 0].max() == pytest.approx(1.15, abs=0.01)
    gt = s.ground_truth
    c = np.asarray(gt["wound_center_base"])
    np.testing.assert_allclose(s.start_look_at, c, atol=1e-9)
    assert 0.35 <= np.hypot(c[0], c[1]) <= 0.55
    assert 0.10 <= c[2] + 0.30 <= 0.20
    assert np.asarray(gt["wound_normal_base"])[2] > 0.7
    # fine triangles on and around the wound, coarse far away
    tgt = s.target_triangle_mask()
    t = s.triangles
    edge = np.linalg.norm(v[t[:, 0]] - v[t[:, 1]], axis=1)
    assert 0.3e-3 < np.median(edge[tgt]) < 1.0e-3
    cen = v[t].mean(axis=1)
    rim = np.asarray(gt["rim_base"])
    from scipy.spatial import cKDTree
    d, _ = cKDTree(rim).query(cen)
    near_skin = (~tgt) & (s.triangle_labels() == 0) & (d < 0.025)
    assert np.percentile(edge[near_skin], 90) < 1.2e-3
    assert np.median(edge[d > 0.2]) > 5e-3


def _occluded_from_above(name: str) -> float:
    """Share of target-wound vertices that a ray straight down the wound normal cannot reach."""
    s = build_phantom(name)
    n = np.asarray(s.ground_truth["wound_normal_base"])
    v = s.vertices_base()
    wound_v = np.unique(s.triangles[s.target_triangle_mask()])
    wound_v = wound_v[s.labels[wound_v] >= 1]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(s.triangles.astype(np.uint32)))
    origin = v[wound_v] + 0.3 * n
    rays = np.hstack([origin, np.broadcast_to(-n, origin.shape)]).astype(np.float32)
    hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return float(np.mean(hit < 0.3 - 5e-4))


def test_undermined_wounds_have_an_overhang():
    stage4 = _occluded_from_above("seymour-stage4")
    stage3 = _occluded_from_above("seymour-stage3")
    flat = _occluded_from_above("vinnie-venous-large")
    assert stage4 > 0.05  # the pocket under the rim
    assert stage3 > 0.02
    assert flat < 0.002  # a flat ulcer is fully visible from above: the measure discriminates


def test_stage4_bed_is_glossy_and_has_all_tissues():
    s = build_phantom("seymour-stage4")
    assert s.glossy_labels and all(1 <= g <= 3 for g in s.glossy_labels)
    tl = s.triangle_labels()[s.target_triangle_mask()]
    assert np.isin(tl, s.glossy_labels).mean() > 0.5
    frac = s.ground_truth["tissue_area_fraction"]
    assert all(frac[k] > 0.05 for k in ("granulation", "fibrin", "necrosis"))
    assert sum(frac.values()) == pytest.approx(1.0)


def test_venous_leg_has_a_smaller_neighbouring_lesion_and_curvature():
    s = build_phantom("vinnie-venous-large")
    tids = s.triangle_wound_ids()
    wound = s.triangle_labels() >= 1
    assert set(np.unique(tids[wound])) == {1, 2}
    v = s.vertices_base()
    t = s.triangles
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    a1, a2 = area[wound & (tids == 1)].sum(), area[wound & (tids == 2)].sum()
    assert a1 > 1.5 * a2
    assert s.ground_truth["wound_surface_area_mm2"] == pytest.approx(a1 * 1e6, rel=1e-9)
    # the target mask excludes the neighbour
    assert s.target_triangle_mask().sum() == (wound & (tids == TARGET_WOUND_ID)).sum()
    # the leg is curved: the skin 30 mm sideways from the wound lies well below its tangent plane
    c = np.asarray(s.ground_truth["wound_center_base"])
    n = np.asarray(s.ground_truth["wound_normal_base"])
    skin = (s.labels == 0)
    d = np.linalg.norm(v - c, axis=1)
    ring = skin & (d > 0.028) & (d < 0.032)
    assert np.percentile((v[ring] - c) @ n, 10) < -0.004
    tilt = np.degrees(np.arccos(n[2]))
    assert 20 < tilt < 45


def test_builds_are_deterministic_cached_and_private():
    a = build_phantom("vinnie-venous-small", seed=0)
    t0 = time.perf_counter()
    b = build_phantom("vinnie-venous-small", seed=0)
    assert time.perf_counter() - t0 < 0.5  # cached
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    a.vertices[:] = 0.0
    a.ground_truth["area_mm2"] = -1
    c = build_phantom("vinnie-venous-small", seed=0)
    assert c.vertices.any() and c.ground_truth["area_mm2"] > 0
    other = build_phantom("vinnie-venous-small", seed=1)
    # the seed changes texture and tissue pattern, not geometry or ground truth
    np.testing.assert_array_equal(other.vertices, c.vertices)
    assert other.ground_truth["volume_mm3"] == c.ground_truth["volume_mm3"]
    assert (other.colors != c.colors).any()
    assert c.extras["build_time_s"] < 15.0
