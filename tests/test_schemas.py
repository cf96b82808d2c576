"""Foxglove protobuf payloads built from our types, decoded back, and the committed gencode."""

from __future__ import annotations

import logging
import time
from types import SimpleNamespace

import numpy as np
import pytest

from woundscan.acquisition.transport import schemas as s
from woundscan.core import transforms as tf
from woundscan.drivers.phoxi.convert import PHOXI_M_HALF
from woundscan.core.types import VISION_COLOR_1280x720, CameraIntrinsics, ScanFrame


def _scanframe(rng, stride_invalid=5):
    h, w = PHOXI_M_HALF.height, PHOXI_M_HALF.width
    pts = rng.uniform(-0.3, 0.3, (h, w, 3)).astype(np.float32)
    pts[..., 2] += 0.65
    pts[::stride_invalid, :] = np.nan
    nrm = rng.normal(size=(h, w, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=2, keepdims=True)
    nrm[1, 1] = np.nan  # a valid point without a normal
    inten = rng.uniform(0, 1, (h, w)).astype(np.float32)
    return ScanFrame(pts, nrm, inten, np.ones((h, w), np.float32), 1700000000.123456789, 7, PHOXI_M_HALF)


def test_pointcloud_is_packed_little_endian_float32_and_roundtrips():
    rng = np.random.default_rng(1)
    n = 1000
    pts = rng.normal(size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    col = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    lab = rng.integers(0, 4, n)
    T = tf.make_T(tf.from_xyz_rpy((0, 0, 0), (0.1, 0.2, 0.3))[:3, :3], (0.4, 0.0, 0.2))
    msg = s.points_to_pointcloud(pts, timestamp=12.5, frame_id="base", normals=nrm, intensity=np.linspace(0, 1, n),
                                 colors=col, labels=lab, T_frame_cloud=T)
    assert msg.DESCRIPTOR.full_name == "foxglove.PointCloud"
    fields = {f.name: (f.offset, f.type) for f in msg.fields}
    F = s.PackedElementField
    assert fields["x"] == (0, F.FLOAT32) and fields["z"] == (8, F.FLOAT32) and fields["normal_x"] == (12, F.FLOAT32)
    assert fields["red"][1] == F.UINT8 and fields["alpha"][0] == fields["red"][0] + 3
    assert fields["label"][1] == F.INT32
    assert msg.point_stride == 36 and len(msg.data) == n * 36
    # the wire format is plain little-endian float32: read it without our decoder
    raw = np.frombuffer(msg.data, dtype="<f4").reshape(n, 9)
    np.testing.assert_array_equal(raw[:, :3], pts.astype(np.float32))

    back = s.pointcloud_to_arrays(s.decode("foxglove.PointCloud", msg.SerializeToString()))
    np.testing.assert_array_equal(back["points"], pts.astype(np.float32))
    np.testing.assert_array_equal(back["normals"], nrm.astype(np.float32))
    np.testing.assert_array_equal(back["colors"], col)
    assert (back["alpha"] == 255).all()
    np.testing.assert_array_equal(back["labels"], lab)
    np.testing.assert_allclose(back["T_frame_cloud"], T, atol=1e-12)
    assert s.from_timestamp(msg.timestamp) == pytest.approx(12.5)
    float_colours = s.pointcloud_to_arrays(s.points_to_pointcloud(pts[:2], timestamp=0, frame_id="b",
                                                                  colors=[[1.0, 0.5, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_array_equal(float_colours["colors"], [[255, 128, 0], [0, 0, 255]])

    with pytest.raises(s.PayloadError, match=r"normals: expected shape \(1000, 3\)"):
        s.points_to_pointcloud(pts, timestamp=0, frame_id="b", normals=nrm[:10])
    with pytest.raises(s.PayloadError, match="colors"):
        s.points_to_pointcloud(pts, timestamp=0, frame_id="b", colors=col[:, :2])
    bad = s.PointCloud(point_stride=12, data=b"\0" * 13)
    bad.fields.add(name="x", offset=0, type=F.FLOAT32)
    with pytest.raises(s.PayloadError, match="missing field 'y'"):
        s.pointcloud_to_arrays(bad)


def test_scanframe_keeps_valid_pixels_and_downsamples_by_stride():
    f = _scanframe(np.random.default_rng(2))
    full = s.pointcloud_to_arrays(s.scanframe_to_pointcloud(f))
    np.testing.assert_array_equal(full["points"], f.points[f.valid])
    np.testing.assert_array_equal(full["intensity"], f.intensity[f.valid])
    nrm = f.normals[f.valid]
    missing = np.isnan(nrm).any(axis=1)
    assert missing.sum() == 1 and (full["normals"][missing] == 0).all()
    np.testing.assert_array_equal(full["normals"][~missing], nrm[~missing])
    live = s.scanframe_to_pointcloud(f, stride=4)
    sub = f.points[::4, ::4]
    assert len(live.data) // live.point_stride == np.isfinite(sub[..., 2]).sum()
    assert live.frame_id == "scanner" and s.from_timestamp(live.timestamp) == pytest.approx(f.timestamp, abs=1e-6)
    assert s.from_timestamp(s.scanframe_to_pointcloud(f, stride=8, timestamp=42.5).timestamp) == 42.5
    with pytest.raises(s.PayloadError, match="stride"):
        s.scanframe_to_pointcloud(f, stride=0)


def test_images_lossless_raw_png_and_lossy_jpeg():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (72, 128, 3), dtype=np.uint8)
    raw = s.rgb_to_raw_image(rgb, timestamp=1.0)
    assert (raw.encoding, raw.width, raw.height, raw.step) == ("rgb8", 128, 72, 384)
    np.testing.assert_array_equal(s.raw_image_to_array(s.decode("foxglove.RawImage", raw.SerializeToString())), rgb)

    png = s.rgb_to_compressed_image(rgb, timestamp=1.0, fmt="png")
    assert png.format == "png" and png.data[:4] == b"\x89PNG"
    np.testing.assert_array_equal(s.compressed_image_to_array(png), rgb)
    smooth = np.dstack([np.tile(np.arange(128, dtype=np.uint8), (72, 1))] * 3)
    jpg = s.rgb_to_compressed_image(smooth, timestamp=1.0, fmt="jpeg", jpeg_quality=90)
    assert jpg.format == "jpeg" and jpg.data[:2] == b"\xff\xd8"
    assert np.abs(s.compressed_image_to_array(jpg).astype(int) - smooth).mean() < 3

    depth = rng.integers(0, 65535, (27, 48), dtype=np.uint16)
    d = s.depth_to_raw_image(depth, timestamp=2.0)
    assert d.encoding == "16UC1" and d.step == 96
    assert d.data[:2] == int(depth[0, 0]).to_bytes(2, "little")
    np.testing.assert_array_equal(s.raw_image_to_array(d), depth)
    # a padded row (step > width * bytes) decodes too
    padded = s.RawImage(width=3, height=2, encoding="mono8", step=4, data=bytes([1, 2, 3, 0, 4, 5, 6, 0]))
    np.testing.assert_array_equal(s.raw_image_to_array(padded), [[1, 2, 3], [4, 5, 6]])
    with pytest.raises(s.PayloadError, match="uint16"):
        s.depth_to_raw_image(depth.astype(np.float32), timestamp=0)
    with pytest.raises(s.PayloadError, match="needs step"):
        s.raw_image_to_array(s.RawImage(width=10, height=10, encoding="rgb8", step=30, data=b"x"))


def test_transforms_poses_and_calibration():
    T = tf.from_xyz_rpy((0.1, -0.2, 0.3), (0.3, -0.5, 2.0))
    ft = s.transform_to_frame_transform(T, parent="base", child="flange", timestamp=3.0)
    assert (ft.parent_frame_id, ft.child_frame_id) == ("base", "flange")
    assert (ft.translation.x, ft.translation.y, ft.translation.z) == pytest.approx((0.1, -0.2, 0.3))
    np.testing.assert_allclose(s.frame_transform_to_matrix(ft), T, atol=1e-12)
    many = s.transforms_to_frame_transforms([("base", "flange", T), ("flange", "scanner", np.eye(4))], timestamp=3.0)
    assert [t.child_frame_id for t in many.transforms] == ["flange", "scanner"]
    # the tree is converted in one vectorised pass: the same bytes as one transform at a time
    rng = np.random.default_rng(3)
    tree = [("base", f"l{k}", tf.from_xyz_rpy(rng.uniform(-1, 1, 3), rng.uniform(-3, 3, 3))) for k in range(12)]
    one_by_one = s.FrameTransforms()
    for parent, child, Tk in tree:
        one_by_one.transforms.append(s.transform_to_frame_transform(Tk, parent=parent, child=child, timestamp=3.0))
    assert s.transforms_to_frame_transforms(tree, timestamp=3.0).SerializeToString() == one_by_one.SerializeToString()
    # ... and a bad transform anywhere in it is named
    for bad, why in ((np.diag([1.0, 1.0, -1.0, 1.0]), "det"), (np.full((4, 4), np.nan), "NaN"),
                     (np.eye(3), "4x4"), (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1e-3, 1.0]]), "last row")):
        with pytest.raises(ValueError, match=f"T_base_l5.*{why}"):
            s.transforms_to_frame_transforms(tree[:5] + [("base", "l5", bad)] + tree[6:], timestamp=3.0)
    np.testing.assert_allclose(s.pose_in_frame_to_matrix(s.pose_in_frame(T, frame_id="base", timestamp=1.0)), T,
                               atol=1e-12)
    with pytest.raises(ValueError, match="T_base_flange"):
        s.transform_to_frame_transform(np.zeros((4, 4)), parent="base", child="flange", timestamp=0)

    intr = CameraIntrinsics(1280, 720, 1297.67, 1298.63, 620.91, 238.28, (0.1, -0.05, 0.001, 0.002, 0.0))
    cc = s.intrinsics_to_camera_calibration(intr, frame_id="color", timestamp=1.0)
    assert list(cc.K) == [1297.67, 0, 620.91, 0, 1298.63, 238.28, 0, 0, 1] and cc.distortion_model == "plumb_bob"
    assert list(cc.P)[:4] == [1297.67, 0, 620.91, 0]
    assert s.camera_calibration_to_intrinsics(cc) == intr
    assert s.camera_calibration_to_intrinsics(s.intrinsics_to_camera_calibration(
        VISION_COLOR_1280x720, frame_id="c", timestamp=0)) == VISION_COLOR_1280x720


def test_hypotheses_scene_update_arrows_point_along_the_optical_axis():
    target = np.array([0.45, 0.0, -0.15])
    hyps = []
    for i, eye in enumerate(([0.45, 0.0, 0.5], [0.2, 0.3, 0.3], [0.7, -0.2, 0.35])):
        hyps.append(SimpleNamespace(T_base_scanner=tf.look_at(eye, target), target=target, kind="frontier",
                                    size=10 * i, visible=5 + i, score=float(i), q=None if i == 0 else np.zeros(7)))
    msg = s.hypotheses_to_scene_update(hyps, timestamp=5.0, selected=2)
    assert msg.deletions[0].type == s.SceneEntityDeletion.ALL
    assert len(msg.entities) == 3
    arrow = msg.entities[1].arrows[0]
    length = np.linalg.norm(target - np.array([0.2, 0.3, 0.3]))
    assert arrow.shaft_length + arrow.head_length == pytest.approx(length)
    # Foxglove draws the arrow along its pose's +x: that must be the scanner's optical axis
    A = s._pose_to_T(arrow.pose)
    np.testing.assert_allclose(A[:3, 0], hyps[1].T_base_scanner[:3, 2], atol=1e-9)
    assert msg.entities[2].arrows[0].color.b == 1.0  # the selected one
    assert msg.entities[1].arrows[0].color.g > msg.entities[0].arrows[0].color.g  # better score → greener
    back = s.scene_update_to_hypotheses(s.decode("foxglove.SceneUpdate", msg.SerializeToString()))
    for h, b in zip(hyps, back):
        np.testing.assert_allclose(b["T_base_scanner"], h.T_base_scanner, atol=1e-9)
        np.testing.assert_allclose(b["target"], target, atol=1e-12)
        assert b["score"] == h.score and b["size"] == h.size and b["reachable"] == (h.q is not None)
    assert [b["selected"] for b in back] == [False, False, True]
    with pytest.raises(s.PayloadError, match="coincides"):
        s.hypotheses_to_scene_update([SimpleNamespace(T_base_scanner=np.eye(4), target=np.zeros(3))], timestamp=0)


def test_log_status_joint_state():
    rec = logging.LogRecord("woundscan.scan", logging.WARNING, "/x/scan.py", 42, "view %d rejected", (3,), None)
    lg = s.log_record_to_log(rec)
    assert (lg.level, lg.message, lg.name, lg.line) == (s.Log.WARNING, "view 3 rejected", "woundscan.scan", 42)
    assert s.make_log(logging.CRITICAL, "x", name="n", timestamp=1).level == s.Log.FATAL
    assert s.make_log(5, "x", name="n", timestamp=1).level == s.Log.UNKNOWN

    st = s.make_status(station="st", state="fault", timestamp=time.time(), fault="arm: following error",
                       metrics={"elapsed_s": 12.0})
    back = s.decode("woundscan.Status", st.SerializeToString())
    assert back.fault == "arm: following error" and back.metrics["elapsed_s"] == 12.0
    js = s.make_joint_state(["j1", "j2"], [0.1, 0.2], timestamp=1.0, velocity_rad_s=[0, 1])
    assert list(s.decode("woundscan.JointState", js.SerializeToString()).velocity_rad_s) == [0, 1]
    with pytest.raises(s.PayloadError, match="2 names but 3 positions"):
        s.make_joint_state(["j1", "j2"], [0, 0, 0], timestamp=0)
    with pytest.raises(s.PayloadError, match="unknown schema"):
        s.decode("foxglove.Nope", b"")
    with pytest.raises(s.PayloadError, match="not a valid message"):
        s.decode("foxglove.Log", b"\xff\xff\xff")
    with pytest.raises(s.PayloadError, match="finite"):
        s.to_timestamp(float("nan"))


def test_committed_gencode_matches_the_proto(tmp_path):
    """Regenerate with grpc_tools.protoc: the descriptor must equal the committed module's
    (compared as descriptors, so a different protoc version's header does not matter)."""
    import ast

    def serialized(src: str) -> bytes:
        start = src.index("AddSerializedFile(") + len("AddSerializedFile(")
        return ast.literal_eval(src[start:src.index(")\n", start)])

    fresh = serialized(s.generate_proto(tmp_path).read_text())
    committed = serialized((s.PROTO_PATH.parent / "woundscan_msgs_pb2.py").read_text())
    assert fresh == committed, "woundscan_msgs_pb2.py is stale: run `python -m woundscan.acquisition.transport.schemas generate`"
    assert s.Status.DESCRIPTOR.file.serialized_pb == committed
    assert s.Status.DESCRIPTOR.file.name == "woundscan/acquisition/transport/woundscan_msgs.proto"
