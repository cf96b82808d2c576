"""``woundscan sim``: snapshot of a scene file in a real process, listing, user errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from woundscan.acquisition.cli import main
from woundscan.core.transforms import make_T
from woundscan.core.types import default_calibration
from woundscan.mocks.scene import save_scene
from woundscan.mocks.world import SimWorld, box_part, plane_part, scene_from_parts

REPO = Path(__file__).resolve().parents[1]
FLOOR_Z = -0.30


def write_scene(tmp_path, normal=(0.3, 0.0, 1.0)):
    """A scene file whose own frame is offset from the base (the bench must honour T_base_scene)."""
    T_base_scene = make_T(None, (0.45, 0.0, FLOOR_Z))
    parts = [plane_part((0, 0, 0), (0, 0, 1), 1.2, n=3, color=(190, 160, 140)),
             box_part((-0.03, -0.03, -0.01), (0.03, 0.03, 0.05), color=(170, 30, 40), label=1)]
    scene = scene_from_parts("cli-step", parts, start_look_at=(0.45, 0.0, FLOOR_Z + 0.05), glossy_labels=(1,),
                             T_base_scene=T_base_scene)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    scene.ground_truth = {"perimeter_mm": 240.0, "area_mm2": 3600.0, "volume_mm3": 180000.0,
                          "wound_normal_base": n.tolist()}
    return save_scene(scene, tmp_path / "scene" / "cli-step.ply"), scene, n


def test_snapshot_of_a_scene_file_in_a_real_process(tmp_path):
    ply, scene, n = write_scene(tmp_path)
    out = tmp_path / "snap"
    env = dict(os.environ, OMP_NUM_THREADS="2")
    r = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "sim", "snapshot", "--scene", str(ply),
                        "--out", str(out), "--half", "--seed", "4", "--perfect-calibration"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "snapshot of cli-step" in r.stdout

    meta = json.loads((out / "meta.json").read_text())
    T_bs_nom = np.array(meta["T_base_scanner"]["nominal"])
    np.testing.assert_allclose(T_bs_nom[:3, 3], np.array(scene.start_look_at) + 0.65 * n, atol=1e-9)
    np.testing.assert_allclose(T_bs_nom[:3, 2], -n, atol=1e-9)  # looking along the wound normal
    assert meta["T_base_scanner"]["error_translation_m"] == pytest.approx(0.0, abs=1e-12)
    assert meta["scanner"]["intrinsics"]["width"] == 1032
    assert meta["scene"]["source"] == str(ply)

    pc = o3d.t.io.read_point_cloud(str(out / "scan.ply"))
    pts = pc.point.positions.numpy().astype(np.float64)
    assert len(pts) == meta["scanner"]["valid_points"] > 100000
    assert "normals" in pc.point and "intensity" in pc.point
    assert np.all((pc.point.intensity.numpy() >= 0) & (pc.point.intensity.numpy() <= 1))
    # points in the base frame, on the scene's surface (perfect calibration: within sensor noise)
    w = SimWorld(scene, default_calibration(), default_calibration())
    d = w.distance_to_surface(pts[::20])
    assert np.median(d) < 3e-4 and np.percentile(d, 99) < 2e-3
    nrm = pc.point.normals.numpy()
    assert np.median(nrm[::20] @ np.array([0, 0, 1.0])) > 0.95  # floor normals point up, not scanner-frame

    color = cv2.imread(str(out / "color.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert color.shape == (720, 1280, 3) and color.dtype == np.uint8
    assert depth.shape == (270, 480) and depth.dtype == np.uint16
    # depth at the principal point = distance from the true depth camera to the surface along its axis
    T_bd = np.array(meta["T_base_depth"]["true"])
    t_axis = w.hits_from(T_bd, np.array([[0.0], [0.0], [1.0]], np.float32)).t_m[0]
    di = meta["camera"]["depth_intrinsics"]
    u, v = int(round(di["cx"])), int(round(di["cy"]))
    c = depth[v - 3:v + 4, u - 3:u + 4]
    assert np.median(c[c > 0]) == pytest.approx(t_axis * 1000.0, abs=10.0)


def test_snapshot_with_joints_uses_the_kinematic_model(tmp_path):
    pytest.importorskip("pinocchio")
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics

    ply, _, _ = write_scene(tmp_path)
    q = [0.0, 0.3, 0.0, 1.5, 0.0, 1.3, 1.5707963]  # scanner ≈ 0.65 m above the floor, looking down
    out = tmp_path / "snapj"
    assert main(["sim", "snapshot", "--scene", str(ply), "--out", str(out), "--half", "--joints", *map(str, q)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["pose"]["mode"] == "joints"
    assert meta["scanner"]["valid_points"] > 100000
    fk = Gen3Kinematics().fk(np.array(q))
    np.testing.assert_allclose(np.array(meta["T_base_flange"]["nominal"]), fk, atol=1e-9)
    # the true flange carries the injected joint-offset error; the hand-eye error adds to the scanner's
    assert meta["T_base_flange"]["error_translation_m"] > 1e-6
    T_true = np.array(meta["T_base_scanner"]["true"])
    T_cal = np.array(meta["calibration_true"]["T_flange_scanner"])
    np.testing.assert_allclose(T_true, np.array(meta["T_base_flange"]["true"]) @ T_cal, atol=1e-12)
    T_nom_cal = np.array(meta["calibration_nominal"]["T_flange_scanner"])
    np.testing.assert_allclose(np.array(meta["T_base_scanner"]["nominal"]), fk @ T_nom_cal, atol=1e-9)


def test_user_errors_are_one_line_and_exit_1(tmp_path, capsys):
    assert main(["sim", "snapshot", "--scene", "no-such-phantom", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no-such-phantom" in err and "seymour-stage4" in err
    ply, _, _ = write_scene(tmp_path)
    assert main(["sim", "snapshot", "--scene", str(ply), "--out", str(tmp_path / "y"), "--joints", *["0"] * 7,
                 "--standoff", "0.6"]) == 1
    assert "cannot be combined with --joints" in capsys.readouterr().err
    assert main(["sim", "snapshot", "--scene", str(ply), "--out", str(tmp_path / "z"), "--standoff", "9"]) == 1
    assert "--standoff = 9.0" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()


def test_phantom_listing_shows_measured_ground_truth(monkeypatch, capsys):
    import woundscan.mocks.phantoms as phantoms

    infos = [phantoms.PhantomInfo("alpha", "first test wound", "torso", {"perimeter_mm": 175.7}, "seed 000", 4),
             phantoms.PhantomInfo("beta", "second test wound", "leg", {"perimeter_mm": None}, "seed 000", 1)]
    gts = {"alpha": {"perimeter_mm": 174.9, "area_mm2": 2382.6, "volume_mm3": 19959.0, "max_depth_mm": 10.7},
           "beta": {"perimeter_mm": 99.9, "area_mm2": 694.0, "volume_mm3": 693.0, "max_depth_mm": 1.5}}

    class _S:
        def __init__(self, gt):
            self.ground_truth = gt

    monkeypatch.setattr(phantoms, "list_phantoms", lambda: infos)
    monkeypatch.setattr(phantoms, "build_phantom", lambda name, seed=0: _S(gts[name]))
    assert main(["sim", "phantoms"]) == 0
    out = capsys.readouterr().out.splitlines()
    alpha = next(line for line in out if line.startswith("alpha"))
    assert "174.9" in alpha and "2382.6" in alpha and "19959" in alpha and "first test wound" in alpha
    assert main(["sim", "phantoms", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["alpha", "beta"]
    assert rows[1]["ground_truth"]["area_mm2"] == 694.0 and rows[0]["reference"]["perimeter_mm"] == 175.7


def test_builtin_phantom_names_are_listed():
    import woundscan.mocks.phantoms as phantoms

    names = [p.name for p in phantoms.list_phantoms()]
    assert {"seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large", "vinnie-venous-small",
            "vinnie-neuropathic"} <= set(names)


def test_snapshot_look_at_and_standoff_on_a_builtin_phantom(tmp_path):
    """``--look-at X Y Z --standoff M`` on a built-in phantom: the nominal scanner pose looks at the
    point from M away, and the scan measured the surface there."""
    import woundscan.mocks.phantoms as phantoms
    from woundscan.core.transforms import look_at

    seed, standoff = 3, 0.55
    scene = phantoms.build_phantom("seymour-stage4", seed)
    w = SimWorld(scene, default_calibration(), default_calibration())
    # a point on the skin 6 cm beside the wound (not the scene's default start_look_at): straight down onto it
    above = np.asarray(scene.start_look_at) + np.array([0.06, 0.02, 0.0])
    T_down = look_at(above + np.array([0.0, 0.0, 0.5]), above, up_hint=(1.0, 0.0, 0.0))
    hit = w.hits_from(T_down, np.array([[0.0], [0.0], [1.0]], np.float32))
    assert hit.hit[0]
    target = T_down[:3, 3] + T_down[:3, 2] * float(hit.t_m[0])
    assert np.linalg.norm(target - scene.start_look_at) > 0.05

    out = tmp_path / "snap"
    env = dict(os.environ, OMP_NUM_THREADS="2")
    r = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "sim", "snapshot", "--scene", "seymour-stage4",
                        "--out", str(out), "--half", "--seed", str(seed), "--look-at", *map(repr, target.tolist()),
                        "--standoff", str(standoff)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "meta.json").read_text())
    assert meta["pose"]["mode"] == "look_at" and meta["pose"]["standoff_m"] == standoff
    np.testing.assert_allclose(meta["pose"]["look_at"], target, atol=1e-12)

    # the nominal scanner pose (what the station believes): origin at the standoff from the target and
    # its optical axis (+z) through it. The snapshot places the flange from the inverse calibration, no
    # IK; the bounds are an IK's (1 mm, 0.5°), measured ~1e-16 m / ~1e-6°.
    T_nom = np.array(meta["T_base_scanner"]["nominal"])
    o, z = T_nom[:3, 3], T_nom[:3, 2]
    v = target - o
    assert np.linalg.norm(v) == pytest.approx(standoff, abs=1e-3)
    assert np.degrees(np.arccos(np.clip(v @ z / np.linalg.norm(v), -1.0, 1.0))) < 0.5
    assert np.linalg.norm(v - (v @ z) * z) < 1e-3  # the axis passes within 1 mm of the target
    # viewed along the wound normal (the scene's default view direction), not straight down
    np.testing.assert_allclose(-z, scene.ground_truth["wound_normal_base"], atol=1e-6)

    # the scan (base frame through the nominal pose, default injected calibration error of a few mm)
    # measured the skin at the target: the points on the optical axis are at the target
    pts = o3d.t.io.read_point_cloud(str(out / "scan.ply")).point.positions.numpy().astype(np.float64)
    assert len(pts) == meta["scanner"]["valid_points"] > 100000
    d = np.linalg.norm(pts - target, axis=1)
    assert np.count_nonzero(d < 0.005) > 50, d.min()  # ~200 seen
    q = pts - o
    on_axis = np.argsort(np.linalg.norm(q - np.outer(q @ z, z), axis=1))[:20]
    assert np.max(d[on_axis]) < 0.005, d[on_axis]  # ~2 mm seen
    assert np.median(q[on_axis] @ z) == pytest.approx(standoff, abs=0.005)
