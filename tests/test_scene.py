"""Scene files: round trip, malformed-file rejection, Open3D export, name/path resolution."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from woundscan.core.errors import ConfigError
from woundscan.mocks.phantoms import build_phantom, resolve_scene
from woundscan.mocks.scene import Scene, SceneError, load_scene, save_scene, sidecar_path


def _grid_scene(n: int = 4) -> Scene:
    xs, ys = np.meshgrid(np.linspace(0, 0.03, n), np.linspace(0, 0.02, n))
    v = np.column_stack([xs.ravel(), ys.ravel(), 0.001 * np.sin(xs.ravel() * 100)])
    tris = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            tris += [[a, a + 1, a + n], [a + 1, a + n + 1, a + n]]
    labels = np.zeros(len(v), np.int32)
    labels[n + 1] = 1
    labels[n + 2] = 3
    colors = (np.arange(len(v) * 3).reshape(-1, 3) * 7 % 256).astype(np.uint8)
    T = np.eye(4)
    T[:3, 3] = (0.45, 0.0, -0.15)
    return Scene("grid", v, np.asarray(tris, np.int32), colors, labels, T_base_scene=T,
                 start_look_at=np.array([0.46, 0.01, -0.15]), glossy_labels=(1,),
                 ground_truth={"perimeter_mm": 12.5, "area_mm2": 3.0, "volume_mm3": 0.5, "note": "hand made"})


def _write_ply(path: Path, vertex_fields: dict[str, np.ndarray], faces: list | np.ndarray, text: bool = False,
               face_dtype: str = "i4") -> None:
    n = len(next(iter(vertex_fields.values())))
    vd = np.empty(n, dtype=[(k, a.dtype.str) for k, a in vertex_fields.items()])
    for k, a in vertex_fields.items():
        vd[k] = a
    fd = np.empty(len(faces), dtype=[("vertex_indices", object)])
    for i, f in enumerate(faces):
        fd["vertex_indices"][i] = np.asarray(f, dtype=face_dtype)
    PlyData([PlyElement.describe(vd, "vertex"),
             PlyElement.describe(fd, "face", val_types={"vertex_indices": face_dtype}, len_types={"vertex_indices": "u1"})],
            text=text).write(str(path))


def _fields(s: Scene) -> dict[str, np.ndarray]:
    return {"x": s.vertices[:, 0].astype("f4"), "y": s.vertices[:, 1].astype("f4"), "z": s.vertices[:, 2].astype("f4"),
            "red": s.colors[:, 0], "green": s.colors[:, 1], "blue": s.colors[:, 2], "label": s.labels.astype("u1")}


def _sidecar(path: Path, **over) -> None:
    meta = {"T_base_scene": np.eye(4).tolist(), "start_look_at": [0.45, 0.0, -0.15], "glossy_labels": [1],
            "ground_truth": {"perimeter_mm": 1.0, "area_mm2": 2.0, "volume_mm3": 3.0}}
    meta.update(over)
    sidecar_path(path).write_text(json.dumps(meta))


def test_round_trip_preserves_everything(tmp_path):
    s = build_phantom("vinnie-neuropathic")
    s.extras["operator_note"] = {"kept": [1, 2, 3]}
    p = save_scene(s, tmp_path / "neuro.ply")
    assert p.exists() and sidecar_path(p).exists()
    ply = PlyData.read(str(p))
    assert ply.text is False and ply.byte_order == "<"
    assert {"x", "y", "z", "red", "green", "blue", "label", "wound_id"} <= set(ply["vertex"].data.dtype.names)
    r = load_scene(p)
    np.testing.assert_array_equal(r.vertices, s.vertices)
    np.testing.assert_array_equal(r.triangles, s.triangles)
    np.testing.assert_array_equal(r.colors, s.colors)
    np.testing.assert_array_equal(r.labels, s.labels)
    np.testing.assert_array_equal(r.wound_ids, s.wound_ids)
    np.testing.assert_array_equal(r.T_base_scene, s.T_base_scene)
    np.testing.assert_array_equal(r.start_look_at, s.start_look_at)
    assert r.glossy_labels == s.glossy_labels
    assert r.name == s.name and r.source == str(p)
    for k in ("perimeter_mm", "area_mm2", "volume_mm3"):
        assert r.ground_truth[k] == pytest.approx(s.ground_truth[k], rel=1e-12)
    np.testing.assert_allclose(np.asarray(r.ground_truth["rim_base"]), np.asarray(s.ground_truth["rim_base"]))
    assert r.ground_truth["tissue_area_fraction"] == pytest.approx(s.ground_truth["tissue_area_fraction"])
    assert r.extras["operator_note"] == {"kept": [1, 2, 3]}
    assert r.extras["body_part"] == s.extras["body_part"]
    np.testing.assert_array_equal(r.target_triangle_mask(), s.target_triangle_mask())


def test_ascii_ply_and_minimal_sidecar_are_accepted(tmp_path):
    s = _grid_scene()
    p = tmp_path / "ascii.ply"
    _write_ply(p, _fields(s), s.triangles, text=True)
    sidecar_path(p).write_text(json.dumps({"T_base_scene": s.T_base_scene.tolist(), "start_look_at": [0.4, 0, -0.2],
                                           "lab_comment": "extra key"}))
    r = load_scene(p)
    assert PlyData.read(str(p)).text is True
    np.testing.assert_allclose(r.vertices, s.vertices, atol=1e-7)  # float32 file
    np.testing.assert_array_equal(r.labels, s.labels)
    np.testing.assert_array_equal(r.colors, s.colors)
    assert r.wound_ids is None and r.glossy_labels == () and r.ground_truth == {}
    assert r.extras == {"lab_comment": "extra key"}
    # without lesion ids every wound triangle is target wound
    np.testing.assert_array_equal(r.target_triangle_mask(), r.triangle_labels() >= 1)


def _malformed(tmp_path: Path, case: str) -> Path:
    s = _grid_scene()
    p = tmp_path / f"{case}.ply"
    f = _fields(s)
    faces: list = s.triangles.tolist()
    side: dict = {}
    if case == "missing_file":
        return p
    if case == "no_label":
        del f["label"]
    elif case == "float_label":
        f["label"] = s.labels.astype("f4")
    elif case == "label_range":
        f["label"] = np.where(np.arange(len(s.labels)) == 3, 7, s.labels).astype("i4")
    elif case == "no_color":
        del f["green"]
    elif case == "empty":
        faces = []
    elif case == "missing_vertex":
        faces[2] = [0, 1, 99]
    elif case == "non_manifold":
        extra = np.array([[0.01, 0.005, 0.01]], "f4")
        for k, col in (("x", 0), ("y", 1), ("z", 2)):
            f[k] = np.concatenate([f[k], extra[:, col]])
        for k in ("red", "green", "blue", "label"):
            f[k] = np.concatenate([f[k], f[k][:1]])
        a, b = faces[0][0], faces[0][1]  # a third face on an interior-free edge pair
        faces.append([a, b, len(f["x"]) - 1])
        faces.append([b, a, faces[1][2]])
    elif case == "quad":
        faces[0] = [0, 1, 5, 4]
    elif case == "nan":
        f["z"] = f["z"].copy()
        f["z"][5] = np.nan
    elif case == "bad_T":
        side["T_base_scene"] = (np.eye(4) * 2).tolist()
    elif case == "T_shape":
        side["T_base_scene"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    elif case == "bad_look_at":
        side["start_look_at"] = [0.4, 0.1]
    elif case == "look_at_nan":
        side["start_look_at"] = [0.4, "x", 0.1]
    elif case == "bad_glossy":
        side["glossy_labels"] = [1, 9]
    elif case == "bad_gt":
        side["ground_truth"] = {"area_mm2": -5}
    _write_ply(p, f, faces)
    if case == "no_sidecar":
        return p
    _sidecar(p, **side)
    if case == "bad_json":
        sidecar_path(p).write_text("{not json")
    if case == "no_T":
        meta = json.loads(sidecar_path(p).read_text())
        del meta["T_base_scene"]
        sidecar_path(p).write_text(json.dumps(meta))
    return p


@pytest.mark.parametrize("case, fragment", [
    ("missing_file", "scene file does not exist"),
    ("no_sidecar", "missing sidecar"),
    ("no_label", "missing integer vertex property 'label'"),
    ("float_label", "'label' must be an integer type"),
    ("label_range", "labels outside 0..3: [7]"),
    ("no_color", "missing vertex colour property 'green'"),
    ("empty", "empty mesh"),
    ("missing_vertex", "faces reference missing vertices: face 2"),
    ("non_manifold", "non-manifold mesh"),
    ("quad", "faces must be triangles: face 0 has 4 vertices"),
    ("nan", "NaN/inf coordinates"),
    ("bad_T", "bad transform"),
    ("T_shape", "expected a 4x4 matrix"),
    ("bad_look_at", "start_look_at must be 3 finite numbers"),
    ("look_at_nan", "start_look_at must be"),
    ("bad_glossy", "glossy_labels has labels outside 0..3: [9]"),
    ("bad_gt", "ground_truth.area_mm2 must be a finite non-negative number"),
    ("bad_json", "sidecar is not valid JSON"),
    ("no_T", "sidecar has no 'T_base_scene'"),
])
def test_malformed_scene_is_rejected_with_the_problem(tmp_path, case, fragment):
    p = _malformed(tmp_path, case)
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    msg = str(ei.value)
    assert fragment in msg
    assert p.stem in msg  # names the file (PLY or its sidecar)
    assert isinstance(ei.value, ConfigError)  # the CLI prints it as one line


def test_the_grid_fixture_itself_loads(tmp_path):
    # guards the malformed cases: each differs from a valid file only by its defect
    p = tmp_path / "ok.ply"
    s = _grid_scene()
    _write_ply(p, _fields(s), s.triangles.tolist())
    _sidecar(p)
    assert len(load_scene(p).triangles) == len(s.triangles)


def test_save_rejects_invalid_scene(tmp_path):
    s = _grid_scene()
    s.labels[0] = 9
    with pytest.raises(SceneError, match="labels outside"):
        save_scene(s, tmp_path / "bad.ply")
    with pytest.raises(SceneError, match=r"\.ply"):
        save_scene(_grid_scene(), tmp_path / "bad.obj")
    assert not (tmp_path / "bad.ply").exists()


def test_to_o3d_frames_colours_normals():
    s = _grid_scene()
    m = s.to_o3d()
    np.testing.assert_allclose(np.asarray(m.vertices), s.vertices_base())
    np.testing.assert_allclose(np.asarray(m.vertex_colors), s.colors / 255.0)
    n = np.asarray(m.vertex_normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert (n[:, 2] > 0.9).all()  # the grid faces +z and T has no rotation
    np.testing.assert_allclose(np.asarray(s.to_o3d("scene").vertices), s.vertices)
    with pytest.raises(ValueError, match="frame"):
        s.to_o3d("camera")


def test_resolve_scene_by_name_path_and_unknown(tmp_path):
    s = _grid_scene()
    p = save_scene(s, tmp_path / "mine.ply")
    assert resolve_scene(str(p)).name == "grid"
    assert resolve_scene(p).source == str(p)
    assert resolve_scene("vinnie-neuropathic").source == "builtin:vinnie-neuropathic"
    with pytest.raises(SceneError) as ei:
        resolve_scene("seymour-stage5")
    for name in ("seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large",
                 "vinnie-venous-small", "vinnie-neuropathic"):
        assert name in str(ei.value)
    with pytest.raises(SceneError, match="does not exist"):
        resolve_scene(tmp_path / "nope.ply")
