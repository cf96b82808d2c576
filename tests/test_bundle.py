"""Handoff bundle: written from synthetic data, read back with Open3D / trimesh / json / cv2 alone."""

from __future__ import annotations

import base64
import json
import os
import re
import stat

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh
from plyfile import PlyData

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.recording.bundle import BundleCloud, BundleWriter, load_manifest, new_scan_id
from woundscan.acquisition.recording.recorder import Recorder
from woundscan.core import transforms as tf
from woundscan.core.errors import ConfigError
from woundscan.core.types import default_calibration
from woundscan.nbv.types import Box

VOI = Box(np.array([0.35, -0.10, -0.25]), np.array([0.55, 0.10, -0.05]))


def _synthetic_views(rng, n_views=3):
    target = np.array([0.45, 0.0, -0.15])
    views = []
    for i in range(n_views):
        eye = target + np.array([0.1 * (i - 1), 0.05 * i, 0.6])
        T_bs = tf.look_at(eye, target)
        T_bf = T_bs @ tf.inv(default_calibration().T_flange_scanner)
        pts_base = target + rng.uniform(-0.05, 0.05, (2000, 3)) * [1, 1, 0.1]
        pts_scanner = tf.apply(tf.inv(T_bs), pts_base)
        color = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
        depth = rng.integers(0, 1200, (27, 48), dtype=np.uint16)
        mask = np.zeros((90, 160), bool)
        mask[30:60, 50:110] = True
        tissue = (mask * rng.integers(1, 4, (90, 160))).astype(np.uint8) if i != 1 else None
        views.append(dict(time_s=1_767_225_600.0 + 10 * i, q_measured=np.linspace(-0.5, 0.5, 7) + i,
                          T_base_flange=T_bf, T_base_scanner=T_bs, T_base_scanner_prior=T_bs,
                          scan_points=pts_scanner, scan_normals=np.tile([0, 0, -1.0], (2000, 1)),
                          scan_intensity=rng.uniform(0, 1, 2000), color=color, depth=depth, mask=mask,
                          tissue=tissue, coverage=0.3 * (i + 1),
                          registration={"fitness": 0.9, "inlier_rmse_m": 0.0004, "accepted": True},
                          timings_s={"move": 2.0, "scan": 1.5, "register": 0.3, "plan": 0.2}))
    return views


def _fused(rng):
    inside = VOI.center + rng.uniform(-0.09, 0.09, (3000, 3)) * [1, 1, 0.2]
    outside = VOI.hi + rng.uniform(0.01, 0.1, (500, 3))
    pts = np.vstack([inside, outside])
    nrm = rng.normal(size=pts.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return BundleCloud(points=pts, colors=rng.integers(0, 256, pts.shape, dtype=np.uint8), normals=nrm,
                       labels=rng.integers(0, 4, len(pts))), len(inside)


async def test_bundle_has_every_field_and_reads_with_standard_tools(tmp_path):
    rng = np.random.default_rng(7)
    out = tmp_path / "scan"
    scan_id = new_scan_id()
    assert re.match(r"^\d{8}T\d{6}Z-[0-9a-f]{6}$", scan_id)
    cfg = {"arm": {"speed_scale": 0.3}, "nbv": {"max_views": 8}}
    calib = default_calibration()
    w = BundleWriter(out, scan_id, config=cfg, calibration=calib, voi=VOI,
                     sim={"scene": "builtin:stage4_pressure_ulcer", "seed": 3}, start_time=1_767_225_590.0)
    rec = Recorder(w.recording_path).start()
    rec.add_calibration(calib)
    views = _synthetic_views(rng)
    for v in views:
        w.add_view(**v)
        rec.write("/camera/color", schemas.rgb_to_compressed_image(v["color"], timestamp=v["time_s"], fmt="png"))
    w.add_timing("detect", 0.8)
    await rec.close()
    cloud, n_inside = _fused(rng)
    w.finish(cloud, "no_hypotheses", end_time=1_767_225_650.0, metrics={"coverage_1mm": 0.93})

    # --- manifest: plain json --------------------------------------------------------------
    m = json.loads((out / "manifest.json").read_text())
    for key in ("format", "format_version", "scan_id", "complete", "start_time", "end_time", "software", "config",
                "calibration", "termination_reason", "volume_of_interest", "views", "recording", "cloud", "sim",
                "timings_s", "report", "conventions"):
        assert key in m, key
    assert m["format"] == "woundscan-bundle" and m["format_version"] == 2 and m["complete"] is True
    assert m["scan_id"] == scan_id and m["termination_reason"] == "no_hypotheses"
    assert m["end_time"] - m["start_time"] == pytest.approx(60.0) and m["start_time_utc"].endswith("Z")
    assert m["software"]["woundscan"] and m["software"]["open3d"] == o3d.__version__
    assert m["config"] == cfg and m["sim"]["scene"] == "builtin:stage4_pressure_ulcer"
    np.testing.assert_allclose(m["calibration"]["T_flange_scanner"], calib.T_flange_scanner)
    assert m["volume_of_interest"] == {"frame": "base", "lo": VOI.lo.tolist(), "hi": VOI.hi.tolist()}
    assert m["timings_s"] == pytest.approx({"move": 6.0, "scan": 4.5, "register": 0.9, "plan": 0.6, "detect": 0.8})
    assert m["metrics"]["coverage_1mm"] == 0.93
    assert [v["index"] for v in m["views"]] == [0, 1, 2]
    for v, src in zip(m["views"], views):
        for key in ("time", "q_measured_rad", "T_base_flange", "T_base_scanner", "files", "registration"):
            assert key in v
        np.testing.assert_allclose(v["q_measured_rad"], src["q_measured"])
        np.testing.assert_allclose(v["T_base_scanner"], src["T_base_scanner"])
        np.testing.assert_allclose(v["T_base_flange"], src["T_base_flange"])
        assert v["scan_frame"] == "scanner" and v["n_points"] == 2000
    assert "tissue" not in m["views"][1]["files"] and "tissue" in m["views"][2]["files"]
    assert m["cloud"]["frame"] == "base" and m["cloud"]["voxel_size_m"] == 0.001
    assert m["cloud"]["n_points"] == n_inside and m["cloud"]["n_points_before_crop"] == n_inside + 500

    # --- cloud.ply: Open3D gets points/colours/normals, plyfile/trimesh also the labels ------
    pcd = o3d.io.read_point_cloud(str(out / "cloud.ply"))
    keep = VOI.contains(cloud.points)
    np.testing.assert_allclose(np.asarray(pcd.points), cloud.points[keep], atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors), cloud.colors[keep] / 255.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.normals), cloud.normals[keep], atol=1e-6)
    ply = PlyData.read(str(out / "cloud.ply"))["vertex"]
    np.testing.assert_array_equal(ply["label"], cloud.labels[keep])
    tm = trimesh.load(str(out / "cloud.ply"))
    assert tm.vertices.shape == (n_inside, 3)
    assert VOI.contains(np.asarray(pcd.points)).all()

    # --- views: PNGs with cv2, the scan PLY with Open3D ---------------------------------------
    for v, src in zip(m["views"], views):
        f = v["files"]
        np.testing.assert_array_equal(cv2.cvtColor(cv2.imread(str(out / f["color"])), cv2.COLOR_BGR2RGB),
                                      src["color"])
        depth = cv2.imread(str(out / f["depth"]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        np.testing.assert_array_equal(depth, src["depth"])
        mask = cv2.imread(str(out / f["mask"]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mask, src["mask"].astype(np.uint8) * 255)
        if src["tissue"] is not None:
            np.testing.assert_array_equal(cv2.imread(str(out / f["tissue"]), cv2.IMREAD_UNCHANGED), src["tissue"])
        scan = o3d.io.read_point_cloud(str(out / f["scan"]))
        in_base = tf.apply(np.asarray(v["T_base_scanner"]), np.asarray(scan.points))
        np.testing.assert_allclose(in_base, tf.apply(src["T_base_scanner"], src["scan_points"]), atol=1e-5)
        assert scan.has_normals()

    # --- report: self-contained HTML with real pictures --------------------------------------
    assert m["report"] == "report.html"
    doc = (out / "report.html").read_text()
    assert scan_id in doc and "no_hypotheses" in doc and "http" not in doc.replace("charset", "")
    imgs = [cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), cv2.IMREAD_COLOR)
            for b in re.findall(r'src="data:image/png;base64,([^"]+)"', doc)]
    assert len(imgs) >= 1 + 1 + 3 + 2  # coverage, timings, 3 thumbnails, 2 model renders
    renders = imgs[-2:]
    for r in renders:
        assert (r != 255).any(axis=2).mean() > 0.05, "the model rendering is empty"

    # --- permissions and names -----------------------------------------------------------------
    for root, dirs, files in os.walk(out):
        assert stat.S_IMODE(os.stat(root).st_mode) == 0o700, root
        for name in files:
            assert stat.S_IMODE(os.stat(os.path.join(root, name)).st_mode) == 0o600, name
            assert re.fullmatch(r"(manifest\.json|recording\.mcap|cloud\.ply|report\.html|scan\.ply|color\.png|"
                                r"depth\.png|mask\.png|tissue\.png)", name), name
        for name in dirs:
            assert re.fullmatch(r"views|\d{3}", name), name
    assert load_manifest(out)["scan_id"] == scan_id


def test_crash_mid_scan_leaves_views_and_an_incomplete_manifest(tmp_path):
    rng = np.random.default_rng(8)
    out = tmp_path / "b"
    w = BundleWriter(out, "20260101T000000Z-abcdef", voi=VOI)
    for v in _synthetic_views(rng, 2):
        w.add_view(**v)
    del w  # the daemon died here: nothing else gets written
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is False and m["termination_reason"] is None and m["end_time"] is None
    assert len(m["views"]) == 2 and all((out / f).exists() for v in m["views"] for f in v["files"].values())
    assert not (out / "cloud.ply").exists()
    assert not [p for p in out.rglob(".*tmp*")], "no temp files left behind"

    with pytest.raises(ConfigError, match="not empty"):
        BundleWriter(out, "20260101T000000Z-abcdef")
    w2 = BundleWriter(out, "20260101T000001Z-bbbbbb", overwrite=True)
    w2.add_view(**_synthetic_views(rng, 1)[0])
    w2.close_incomplete("fault: arm: following error")
    m2 = load_manifest(out)
    assert m2["complete"] is False and m2["termination_reason"] == "fault: arm: following error"
    assert len(m2["views"]) == 1 and m2["scan_id"] == "20260101T000001Z-bbbbbb"

    other = tmp_path / "not_a_bundle"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="not empty"):
        BundleWriter(other, "20260101T000000Z-abcdef", overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    for bad in ("Jane Doe", "../x", "", "MRN/12345"):
        with pytest.raises(ConfigError, match="scan id"):
            BundleWriter(tmp_path / "c", bad)


def test_open3d_cloud_input_and_bad_inputs(tmp_path):
    rng = np.random.default_rng(9)
    w = BundleWriter(tmp_path / "o", "s-1")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(100, 3))))
    pcd.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (100, 3)))
    with pytest.raises(Exception, match="depth must be uint16"):
        w.add_view(**{**_synthetic_views(rng, 1)[0], "depth": np.zeros((4, 4), np.float32)})
    with pytest.raises(Exception, match="NaN"):
        w.add_view(**{**_synthetic_views(rng, 1)[0], "scan_points": np.full((5, 3), np.nan)})
    w.finish(pcd, "view_budget", labels=np.ones(100, int), report=False)
    back = o3d.io.read_point_cloud(str(tmp_path / "o" / "cloud.ply"))
    assert len(back.points) == 100 and back.has_colors() and not back.has_normals()
    m = load_manifest(tmp_path / "o")
    assert m["cloud"]["cropped_to_volume_of_interest"] is False and m["report"] is None
    assert m["cloud"]["properties"] == ["x", "y", "z", "red", "green", "blue", "label"]
