"""Wire payloads: our types → protobuf messages with the Foxglove schema names, and back.

Every live topic (Zenoh) and every recorded channel (MCAP) carries one of these messages, so a
Foxglove user sees images, clouds, transforms and hypotheses without a custom extension, and a
monitor decodes them with ``foxglove_schemas_protobuf`` alone.

Choices (documented in docs/keyspace.md):

* Point clouds are ``foxglove.PointCloud`` with packed little-endian fields: ``x y z`` float32,
  then optionally ``normal_x normal_y normal_z`` float32, ``intensity`` float32 (0..1),
  ``red green blue alpha`` uint8 (Foxglove's "RGBA (separate fields)" colour mode) and
  ``label`` int32. Metres, in ``frame_id``.
* Colour images: ``foxglove.RawImage`` ``rgb8`` (lossless, recording), ``foxglove.CompressedImage``
  ``png`` (lossless, recording) or ``jpeg`` (lossy, live view only). Depth: ``RawImage`` ``16UC1``
  little-endian, millimetres, 0 = no data — exactly what the device sends.
* Our own small messages (``woundscan.Status``, ``woundscan.JointState``) are protobuf, defined in
  ``woundscan_msgs.proto`` beside this module; the generated module is committed and checked by a test.
* Commands (bus queryables) are JSON validated by pydantic, see ``woundscan.acquisition.transport.bus``.

Messages are built from numpy arrays without Python-level loops over points, so a 3.2 Mpoint
PhoXi frame converts in tens of milliseconds.
"""

from __future__ import annotations

import logging
import math
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError, Message
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from woundscan.acquisition.transport.woundscan_msgs_pb2 import AnalysisResult, BundleReady, JointState, Status
from woundscan.core.transforms import check_T, make_T
from woundscan.core.types import CameraIntrinsics, ScanFrame

__all__ = [
    "AnalysisResult", "ArrowPrimitive", "BundleReady", "CameraCalibration", "CompressedImage", "FrameTransform", "FrameTransforms", "JointState",
    "Log", "PointCloud", "PoseInFrame", "RawImage", "SceneUpdate", "Status", "MESSAGE_TYPES", "PayloadError",
    "to_timestamp", "from_timestamp", "points_to_pointcloud", "scanframe_to_pointcloud", "pointcloud_to_arrays",
    "rgb_to_raw_image", "depth_to_raw_image", "raw_image_to_array", "rgb_to_compressed_image",
    "compressed_image_to_array", "transform_to_frame_transform", "frame_transform_to_matrix",
    "transforms_to_frame_transforms", "pose_in_frame", "pose_in_frame_to_matrix", "hypotheses_to_scene_update",
    "scene_update_to_hypotheses", "intrinsics_to_camera_calibration", "camera_calibration_to_intrinsics",
    "make_log", "log_record_to_log", "make_status", "make_joint_state", "decode", "schema_name",
]

_F = PackedElementField
_NUMPY_OF = {_F.UINT8: "u1", _F.INT8: "i1", _F.UINT16: "<u2", _F.INT16: "<i2", _F.UINT32: "<u4",
             _F.INT32: "<i4", _F.FLOAT32: "<f4", _F.FLOAT64: "<f8"}

# Every message type that may appear on a woundscan topic or MCAP channel, by schema name.
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (RawImage, CompressedImage, PointCloud, FrameTransform, FrameTransforms, PoseInFrame, SceneUpdate,
                CameraCalibration, Log, Status, JointState, BundleReady, AnalysisResult)
}


class PayloadError(ValueError):
    """A payload cannot be built from, or decoded into, the data given. The message says which field."""


def schema_name(msg: Message | type[Message]) -> str:
    return msg.DESCRIPTOR.full_name


def decode(schema: str, data: bytes) -> Message:
    """Parse ``data`` as the message type named ``schema`` (e.g. ``"foxglove.PointCloud"``)."""
    cls = MESSAGE_TYPES.get(schema)
    if cls is None:
        raise PayloadError(f"unknown schema {schema!r} (known: {', '.join(sorted(MESSAGE_TYPES))})")
    msg = cls()
    try:
        msg.ParseFromString(bytes(data))
    except DecodeError as e:
        raise PayloadError(f"{schema}: payload is not a valid message: {e}") from e
    return msg


# --- time -----------------------------------------------------------------------------------

def to_timestamp(t_s: float) -> Timestamp:
    """``time.time()`` seconds → protobuf Timestamp (nanosecond resolution)."""
    if not math.isfinite(t_s):
        raise PayloadError(f"timestamp must be finite, got {t_s}")
    ts = Timestamp()
    ts.FromNanoseconds(int(round(t_s * 1e9)))
    return ts


def from_timestamp(ts: Timestamp) -> float:
    return ts.seconds + ts.nanos * 1e-9


# --- point clouds ---------------------------------------------------------------------------

def _as_n3(name: str, a: ArrayLike, n: int | None) -> NDArray[np.float32]:
    arr = np.asarray(a, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise PayloadError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def points_to_pointcloud(points: ArrayLike, *, timestamp: float, frame_id: str,
                         normals: ArrayLike | None = None, intensity: ArrayLike | None = None,
                         colors: ArrayLike | None = None, labels: ArrayLike | None = None,
                         T_frame_cloud: ArrayLike | None = None) -> PointCloud:
    """N×3 points (m) and optional per-point attributes → packed ``foxglove.PointCloud``.

    ``colors`` N×3 (or N×4 with alpha) either uint8 or float in 0..1. ``T_frame_cloud`` is the
    cloud's pose in ``frame_id`` (identity when omitted), so a scanner-frame cloud can be shown
    in the base frame without transforming 3 M points here.
    """
    pts = _as_n3("points", points, None)
    n = pts.shape[0]
    # Every field group is one or more 4-byte words (rgba packs four uint8 into one), so the
    # buffer is an N×words float32 matrix filled column-block by column-block: ~10x faster than
    # a numpy structured array for a 3 Mpoint frame, and every float32 stays 4-byte aligned.
    layout: list[tuple[str, int]] = [("x", _F.FLOAT32), ("y", _F.FLOAT32), ("z", _F.FLOAT32)]
    blocks: list[NDArray] = [pts]
    if normals is not None:
        blocks.append(_as_n3("normals", normals, n))
        layout += [("normal_x", _F.FLOAT32), ("normal_y", _F.FLOAT32), ("normal_z", _F.FLOAT32)]
    if intensity is not None:
        it = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if it.shape[0] != n:
            raise PayloadError(f"intensity: expected {n} values, got {it.shape[0]}")
        blocks.append(it[:, None])
        layout.append(("intensity", _F.FLOAT32))
    if colors is not None:
        c = np.asarray(colors)
        if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
            raise PayloadError(f"colors: expected shape ({n}, 3) or ({n}, 4), got {c.shape}")
        if c.dtype != np.uint8:
            c = np.clip(np.rint(np.asarray(c, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        rgba = np.empty((n, 4), np.uint8)
        rgba[:, :3] = c[:, :3]
        rgba[:, 3] = c[:, 3] if c.shape[1] == 4 else 255
        blocks.append(rgba.view("<f4"))  # reinterpret the 4 bytes; copied bit-exact below
        layout += [("red", _F.UINT8), ("green", _F.UINT8), ("blue", _F.UINT8), ("alpha", _F.UINT8)]
    if labels is not None:
        lb = np.asarray(labels).reshape(-1)
        if lb.shape[0] != n:
            raise PayloadError(f"labels: expected {n} values, got {lb.shape[0]}")
        blocks.append(lb.astype("<i4")[:, None].view("<f4"))
        layout.append(("label", _F.INT32))
    words = sum(b.shape[1] for b in blocks)
    stride = 4 * words
    buf = np.empty((n, words), dtype="<u4")
    col = 0
    for b in blocks:
        # copy as uint32 so NaN payloads and packed uint8/int32 bits survive unchanged
        buf[:, col:col + b.shape[1]] = np.ascontiguousarray(b, dtype="<f4").view("<u4")
        col += b.shape[1]
    offsets, off = [], 0
    for _, typ in layout:
        offsets.append(off)
        off += np.dtype(_NUMPY_OF[typ]).itemsize
    names = [(name, _NUMPY_OF[typ], typ) for name, typ in layout]

    msg = PointCloud(frame_id=frame_id, point_stride=stride, data=buf.tobytes())
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    msg.pose.CopyFrom(_pose(np.eye(4) if T_frame_cloud is None else check_T(T_frame_cloud, "T_frame_cloud")))
    for (name, _, typ), o in zip(names, offsets):
        msg.fields.add(name=name, offset=o, type=typ)
    return msg


def scanframe_to_pointcloud(frame: ScanFrame, *, stride: int = 1, frame_id: str = "scanner",
                            T_frame_scanner: ArrayLike | None = None, with_normals: bool = True,
                            colors: ArrayLike | None = None, timestamp: float | None = None) -> PointCloud:
    """A PhoXi ``ScanFrame`` → PointCloud of its valid pixels (scanner optical frame by default).

    ``stride`` > 1 keeps every stride-th row and column (the live view's downsampling; the
    recording uses stride 1). ``colors`` optional H×W×3 per-pixel colour (e.g. RGB projected on the
    scan). ``timestamp`` defaults to the frame's capture time.
    """
    if not 1 <= stride <= 64:
        raise PayloadError(f"stride must be in 1..64, got {stride}")
    pts = frame.points[::stride, ::stride]
    h, w = pts.shape[:2]
    # flat indices + take: boolean-mask indexing of an H×W×3 grid is ~3x slower for a full frame
    idx = np.flatnonzero(np.isfinite(pts[..., 2]))
    nrm = None
    if with_normals:
        nrm = np.take(frame.normals[::stride, ::stride].reshape(h * w, 3), idx, axis=0)
        nrm[np.isnan(nrm)] = 0.0  # a valid point may lack a normal; the 0 vector means "unknown"
    col = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape[:2] != frame.points.shape[:2] or c.ndim != 3:
            raise PayloadError(f"colors: expected a {frame.points.shape[:2]} image, got {c.shape}")
        col = np.take(c[::stride, ::stride].reshape(h * w, c.shape[2]), idx, axis=0)
    return points_to_pointcloud(np.take(pts.reshape(h * w, 3), idx, axis=0),
                                timestamp=frame.timestamp if timestamp is None else timestamp,
                                frame_id=frame_id, normals=nrm,
                                intensity=np.take(frame.intensity[::stride, ::stride].reshape(-1), idx), colors=col,
                                T_frame_cloud=T_frame_scanner)


def pointcloud_to_arrays(msg: PointCloud) -> dict[str, NDArray]:
    """Decode a packed PointCloud: ``points`` N×3 and, when present, ``normals`` N×3, ``intensity`` N,
    ``colors`` N×3 uint8, ``alpha`` N uint8, ``labels`` N int32, plus every other field by name and
    ``T_frame_cloud`` (the message's pose)."""
    fields = {f.name: f for f in msg.fields}
    for req in ("x", "y", "z"):
        if req not in fields:
            raise PayloadError(f"PointCloud: missing field {req!r}")
    if msg.point_stride <= 0:
        raise PayloadError(f"PointCloud: point_stride must be positive, got {msg.point_stride}")
    if len(msg.data) % msg.point_stride:
        raise PayloadError(f"PointCloud: {len(msg.data)} data bytes is not a multiple of stride {msg.point_stride}")
    for f in msg.fields:
        if f.type not in _NUMPY_OF:
            raise PayloadError(f"PointCloud: field {f.name!r} has unknown type {f.type}")
        if f.offset + np.dtype(_NUMPY_OF[f.type]).itemsize > msg.point_stride:
            raise PayloadError(f"PointCloud: field {f.name!r} at offset {f.offset} overruns stride {msg.point_stride}")
    dt = np.dtype({"names": [f.name for f in msg.fields], "formats": [_NUMPY_OF[f.type] for f in msg.fields],
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_stride})
    rec = np.frombuffer(msg.data, dtype=dt)
    out: dict[str, NDArray] = {"points": np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float32)}
    if all(k in fields for k in ("normal_x", "normal_y", "normal_z")):
        out["normals"] = np.column_stack([rec["normal_x"], rec["normal_y"], rec["normal_z"]]).astype(np.float32)
    if all(k in fields for k in ("red", "green", "blue")):
        out["colors"] = np.column_stack([rec["red"], rec["green"], rec["blue"]]).astype(np.uint8)
    if "alpha" in fields:
        out["alpha"] = np.array(rec["alpha"])
    if "intensity" in fields:
        out["intensity"] = np.array(rec["intensity"], dtype=np.float32)
    if "label" in fields:
        out["labels"] = np.array(rec["label"], dtype=np.int32)
    for f in msg.fields:
        if f.name not in ("x", "y", "z", "normal_x", "normal_y", "normal_z", "red", "green", "blue", "alpha",
                          "intensity", "label"):
            out[f.name] = np.array(rec[f.name])
    out["T_frame_cloud"] = _pose_to_T(msg.pose) if msg.HasField("pose") else np.eye(4)
    return out


# --- images ---------------------------------------------------------------------------------

def rgb_to_raw_image(rgb: ArrayLike, *, timestamp: float, frame_id: str = "color") -> RawImage:
    """H×W×3 uint8 RGB → lossless ``RawImage`` ``rgb8``."""
    a = np.ascontiguousarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise PayloadError(f"rgb: expected HxWx3 uint8, got {a.dtype} {a.shape}")
    msg = RawImage(frame_id=frame_id, width=a.shape[1], height=a.shape[0], encoding="rgb8", step=a.shape[1] * 3,
                   data=a.tobytes())
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    return msg


def depth_to_raw_image(depth_mm: ArrayLike, *, timestamp: float, frame_id: str = "depth") -> RawImage:
    """H×W uint16 millimetres (0 = no data) → ``RawImage`` ``16UC1`` little-endian."""
    a = np.asarray(depth_mm)
    if a.ndim != 2 or a.dtype != np.uint16:
        raise PayloadError(f"depth: expected HxW uint16 millimetres, got {a.dtype} {a.shape}")
    a = np.ascontiguousarray(a, dtype="<u2")
    msg = RawImage(frame_id=frame_id, width=a.shape[1], height=a.shape[0], encoding="16UC1", step=a.shape[1] * 2,
                   data=a.tobytes())
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    return msg


_RAW_ENCODINGS = {"rgb8": ("u1", 3), "bgr8": ("u1", 3), "mono8": ("u1", 1), "8UC1": ("u1", 1),
                  "16UC1": ("<u2", 1), "mono16": ("<u2", 1), "32FC1": ("<f4", 1)}


def raw_image_to_array(msg: RawImage) -> NDArray:
    """Decode a RawImage (``rgb8``/``bgr8``/``mono8``/``16UC1``/``mono16``/``32FC1``), honouring ``step``."""
    if msg.encoding not in _RAW_ENCODINGS:
        raise PayloadError(f"RawImage: unsupported encoding {msg.encoding!r}")
    fmt, ch = _RAW_ENCODINGS[msg.encoding]
    item = np.dtype(fmt).itemsize
    row = msg.width * ch * item
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise PayloadError(f"RawImage: {msg.width}x{msg.height} {msg.encoding} needs step >= {row} and "
                           f"{msg.step * msg.height} bytes, got step {msg.step} and {len(msg.data)} bytes")
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * msg.height).reshape(msg.height, msg.step)
    img = np.ascontiguousarray(rows[:, :row]).view(fmt).reshape(msg.height, msg.width, ch)
    img = img.astype(np.dtype(fmt).newbyteorder("="), copy=False)
    return img[..., 0] if ch == 1 else img


def rgb_to_compressed_image(rgb: ArrayLike, *, timestamp: float, frame_id: str = "color", fmt: str = "png",
                            jpeg_quality: int = 85) -> CompressedImage:
    """H×W×3 uint8 RGB → ``CompressedImage``. ``png`` is lossless (recording); ``jpeg`` is for the live view."""
    import cv2

    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise PayloadError(f"rgb: expected HxWx3 uint8, got {a.dtype} {a.shape}")
    bgr = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, enc = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif fmt == "jpeg":
        if not 1 <= jpeg_quality <= 100:
            raise PayloadError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise PayloadError(f"fmt must be 'png' or 'jpeg', got {fmt!r}")
    if not ok:
        raise PayloadError(f"OpenCV could not encode a {a.shape} image as {fmt}")
    msg = CompressedImage(frame_id=frame_id, format=fmt, data=enc.tobytes())
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    return msg


def compressed_image_to_array(msg: CompressedImage) -> NDArray[np.uint8]:
    """Decode a CompressedImage to H×W×3 RGB uint8 (or H×W for single-channel / 16-bit PNGs)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PayloadError(f"CompressedImage: cannot decode {len(msg.data)} bytes of {msg.format!r}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


# --- poses and transforms -------------------------------------------------------------------

def _pose(T: NDArray[np.float64]) -> Pose:
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    return p


def _quat_T(q, t) -> NDArray[np.float64]:
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
        raise PayloadError(f"quaternion {quat.tolist()} is not a rotation")
    return make_T(Rotation.from_quat(quat).as_matrix(), (t.x, t.y, t.z))


def _pose_to_T(p: Pose) -> NDArray[np.float64]:
    if not p.HasField("orientation"):
        return make_T(None, (p.position.x, p.position.y, p.position.z))
    return _quat_T(p.orientation, p.position)


def transform_to_frame_transform(T_parent_child: ArrayLike, *, parent: str, child: str,
                                 timestamp: float) -> FrameTransform:
    """``T_parent_child`` → FrameTransform (Foxglove: the child frame's pose in the parent frame,
    which is exactly the transform mapping child points into the parent)."""
    T = check_T(T_parent_child, f"T_{parent}_{child}")
    msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = (float(v) for v in q)
    return msg


def frame_transform_to_matrix(msg: FrameTransform) -> NDArray[np.float64]:
    return _quat_T(msg.rotation, msg.translation)


def transforms_to_frame_transforms(transforms: Iterable[tuple[str, str, ArrayLike]], *,
                                   timestamp: float) -> FrameTransforms:
    """``[(parent, child, T_parent_child), …]`` → one FrameTransforms message (the ``tf`` topic).

    The daemon builds one at 10 Hz on its event loop: the whole tree is checked and converted in
    one vectorised pass (per transform, ``check_T`` and a scipy ``Rotation`` took 0.6 ms — 7 ms of
    loop time per message). A transform that fails the check is then named by ``check_T``.
    """
    items = list(transforms)
    msg = FrameTransforms()
    if not items:
        return msg
    Ts = np.stack([np.asarray(T, dtype=np.float64) if np.shape(T) == (4, 4) else np.full((4, 4), np.nan)
                   for _, _, T in items])
    R = Ts[:, :3, :3]
    RtR = np.einsum("nji,njk->nik", R, R)
    ok = (np.isfinite(Ts).all(axis=(1, 2)) & (np.abs(Ts[:, 3] - (0.0, 0.0, 0.0, 1.0)).max(axis=1) <= 1e-9)
          & (np.abs(RtR - np.eye(3)).max(axis=(1, 2)) <= 1e-6))
    ok[ok] &= np.linalg.det(R[ok]) >= 0
    for k in np.flatnonzero(~ok):
        parent, child, T = items[k]
        check_T(T, f"T_{parent}_{child}")  # raises with the precise reason
    quats = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    stamp = to_timestamp(timestamp)
    for (parent, child, _), T, qt in zip(items, Ts.tolist(), quats.tolist()):
        ft = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
        ft.timestamp.CopyFrom(stamp)
        ft.translation.x, ft.translation.y, ft.translation.z = T[0][3], T[1][3], T[2][3]
        ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = qt
    return msg


def pose_in_frame(T_frame_x: ArrayLike, *, frame_id: str, timestamp: float) -> PoseInFrame:
    msg = PoseInFrame(frame_id=frame_id)
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    msg.pose.CopyFrom(_pose(check_T(T_frame_x, "pose")))
    return msg


def pose_in_frame_to_matrix(msg: PoseInFrame) -> NDArray[np.float64]:
    return _pose_to_T(msg.pose)


# --- NBV hypotheses -------------------------------------------------------------------------

# Foxglove arrows point along their pose's +x; our scanner looks along its optical +z.
_R_OPTICAL_TO_ARROW = Rotation.from_euler("y", -np.pi / 2).as_matrix()


def _score_color(rank01: float, alpha: float = 0.9) -> Color:
    # red (worst) → green (best): easy to read at a glance in the 3D panel
    return Color(r=float(1.0 - rank01), g=float(rank01), b=0.2, a=alpha)


def hypotheses_to_scene_update(hypotheses: Sequence[Any], *, timestamp: float, frame_id: str = "base",
                               selected: int | None = None, target_cube_m: float = 0.01) -> SceneUpdate:
    """NBV view hypotheses (``woundscan.nbv.types.ViewHypothesis``-like: ``T_base_scanner``, ``target``, ``kind``,
    ``score``, ``size``, ``visible``, ``q``) → SceneUpdate with one entity per hypothesis: an arrow from
    the scanner position to its target along the optical axis and a cube at the target.

    The update first deletes every previous entity so stale hypotheses disappear. ``selected`` (an
    index) is drawn blue and marked in the entity metadata.
    """
    msg = SceneUpdate()
    dele = msg.deletions.add(type=SceneEntityDeletion.ALL)
    dele.timestamp.CopyFrom(to_timestamp(timestamp))
    scores = np.array([float(getattr(h, "score", 0.0)) for h in hypotheses], dtype=np.float64)
    order = np.argsort(np.argsort(scores)) if len(scores) else np.array([], dtype=np.int64)
    for i, h in enumerate(hypotheses):
        T = check_T(h.T_base_scanner, f"hypotheses[{i}].T_base_scanner")
        target = np.asarray(h.target, dtype=np.float64).reshape(3)
        length = float(np.linalg.norm(target - T[:3, 3]))
        if not np.isfinite(length) or length <= 0:
            raise PayloadError(f"hypotheses[{i}]: target coincides with the scanner position")
        ent = SceneEntity(frame_id=frame_id, id=f"hypothesis/{i}", frame_locked=False)
        ent.timestamp.CopyFrom(to_timestamp(timestamp))
        rank = float(order[i]) / max(len(hypotheses) - 1, 1)
        color = Color(r=0.1, g=0.4, b=1.0, a=1.0) if i == selected else _score_color(rank)
        A = make_T(T[:3, :3] @ _R_OPTICAL_TO_ARROW, T[:3, 3])
        ent.arrows.append(ArrowPrimitive(pose=_pose(A), shaft_length=0.8 * length, shaft_diameter=0.004,
                                         head_length=0.2 * length, head_diameter=0.012, color=color))
        cube = CubePrimitive(pose=_pose(make_T(T[:3, :3], target)), color=color)
        cube.size.x = cube.size.y = cube.size.z = target_cube_m
        ent.cubes.append(cube)
        meta = {"kind": str(getattr(h, "kind", "")), "score": repr(float(getattr(h, "score", 0.0))),
                "size": str(int(getattr(h, "size", 0))), "visible": str(int(getattr(h, "visible", 0))),
                "reachable": str(getattr(h, "q", None) is not None).lower(),
                "selected": str(i == selected).lower()}
        ent.metadata.extend(KeyValuePair(key=k, value=v) for k, v in meta.items())
        msg.entities.append(ent)
    return msg


def scene_update_to_hypotheses(msg: SceneUpdate) -> list[dict[str, Any]]:
    """Decode what ``hypotheses_to_scene_update`` wrote: per entity ``T_base_scanner``, ``target``,
    ``kind``, ``score``, ``size``, ``visible``, ``reachable``, ``selected``."""
    out = []
    for ent in msg.entities:
        if not ent.arrows or not ent.cubes:
            raise PayloadError(f"SceneUpdate entity {ent.id!r}: expected an arrow and a cube")
        A = _pose_to_T(ent.arrows[0].pose)
        T = make_T(A[:3, :3] @ _R_OPTICAL_TO_ARROW.T, A[:3, 3])
        meta = {kv.key: kv.value for kv in ent.metadata}
        out.append({"id": ent.id, "T_base_scanner": T, "target": _pose_to_T(ent.cubes[0].pose)[:3, 3],
                    "kind": meta.get("kind", ""), "score": float(meta.get("score", "nan")),
                    "size": int(meta.get("size", "0")), "visible": int(meta.get("visible", "0")),
                    "reachable": meta.get("reachable") == "true", "selected": meta.get("selected") == "true"})
    return out


# --- calibration ----------------------------------------------------------------------------

def intrinsics_to_camera_calibration(intr: CameraIntrinsics, *, frame_id: str, timestamp: float) -> CameraCalibration:
    """Pinhole intrinsics → CameraCalibration (``plumb_bob`` = OpenCV k1 k2 p1 p2 k3; R identity; P = [K|0])."""
    msg = CameraCalibration(frame_id=frame_id, width=intr.width, height=intr.height, distortion_model="plumb_bob")
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    msg.D.extend(float(d) for d in intr.distortion)
    msg.K.extend(float(v) for v in intr.K.reshape(-1))
    msg.R.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    msg.P.extend([intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    return msg


def camera_calibration_to_intrinsics(msg: CameraCalibration) -> CameraIntrinsics:
    if len(msg.K) != 9:
        raise PayloadError(f"CameraCalibration: K must have 9 values, got {len(msg.K)}")
    K = list(msg.K)
    return CameraIntrinsics(msg.width, msg.height, K[0], K[4], K[2], K[5], tuple(msg.D))


# --- log, status, joints --------------------------------------------------------------------

_LOG_LEVELS = ((logging.CRITICAL, Log.FATAL), (logging.ERROR, Log.ERROR), (logging.WARNING, Log.WARNING),
               (logging.INFO, Log.INFO), (logging.DEBUG, Log.DEBUG))


def make_log(level: int, message: str, *, name: str, timestamp: float, file: str = "", line: int = 0) -> Log:
    """A ``foxglove.Log``; ``level`` is a Python logging level (mapped to the nearest Foxglove level)."""
    lv = next((fx for py, fx in _LOG_LEVELS if level >= py), Log.UNKNOWN)
    msg = Log(level=lv, message=message, name=name, file=file, line=max(int(line), 0))
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    return msg


def log_record_to_log(record: logging.LogRecord) -> Log:
    return make_log(record.levelno, record.getMessage(), name=record.name, timestamp=record.created,
                    file=record.pathname, line=record.lineno)


def make_status(*, station: str, state: str, timestamp: float, scan_id: str = "", views_done: int = 0,
                fault: str = "", message: str = "", metrics: dict[str, float] | None = None) -> Status:
    msg = Status(station=station, state=state, scan_id=scan_id, views_done=int(views_done), fault=fault,
                 message=message)
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    for k, v in (metrics or {}).items():
        msg.metrics[k] = float(v)
    return msg


def make_bundle_ready(*, station: str, scan_id: str, bundle_path: str, format_version: int, timestamp: float,
                      termination_reason: str = "", views: int = 0) -> BundleReady:
    msg = BundleReady(station=station, scan_id=scan_id, bundle_path=bundle_path, format_version=int(format_version),
                      termination_reason=termination_reason, views=int(views))
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    return msg


def make_analysis_result(*, station: str, scan_id: str, analysis_path: str, timestamp: float, format_version: int = 0,
                         values: dict[str, float] | None = None, uncertainty: dict[str, float] | None = None,
                         flags: Sequence[str] = (), error: str = "") -> AnalysisResult:
    msg = AnalysisResult(station=station, scan_id=scan_id, analysis_path=analysis_path,
                         format_version=int(format_version), flags=list(flags), error=error)
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    for k, v in (values or {}).items():
        msg.values[k] = float(v)
    for k, v in (uncertainty or {}).items():
        msg.uncertainty[k] = float(v)
    return msg


def make_joint_state(names: Sequence[str], position_rad: ArrayLike, *, timestamp: float,
                     velocity_rad_s: ArrayLike | None = None, effort_nm: ArrayLike | None = None) -> JointState:
    pos = np.asarray(position_rad, dtype=np.float64).reshape(-1)
    if len(names) != pos.shape[0]:
        raise PayloadError(f"joint state: {len(names)} names but {pos.shape[0]} positions")
    msg = JointState(name=list(names), position_rad=pos.tolist())
    msg.timestamp.CopyFrom(to_timestamp(timestamp))
    for fld, val in (("velocity_rad_s", velocity_rad_s), ("effort_nm", effort_nm)):
        if val is not None:
            a = np.asarray(val, dtype=np.float64).reshape(-1)
            if a.shape[0] != pos.shape[0]:
                raise PayloadError(f"joint state: {fld} has {a.shape[0]} values, expected {pos.shape[0]}")
            getattr(msg, fld).extend(a.tolist())
    return msg


# --- code generation ------------------------------------------------------------------------

PROTO_PATH = Path(__file__).with_name("woundscan_msgs.proto")


def generate_proto(out_root: str | Path) -> Path:
    """Run protoc (grpcio-tools) on ``woundscan_msgs.proto``; returns the generated ``_pb2.py``.

    ``out_root`` plays the role of the repository root: the proto is compiled by its import path
    ``woundscan/acquisition/transport/woundscan_msgs.proto`` (through the package's link), so the
    module knows itself as ``woundscan.acquisition.transport.woundscan_msgs_pb2`` and its descriptor
    cannot clash with another file in protobuf's global pool.
    """
    import grpc_tools
    from grpc_tools import protoc

    import woundscan

    root = Path(woundscan.__file__).parent.parent  # where the package is: the repository or site-packages
    rel = Path("woundscan", "acquisition", "transport", PROTO_PATH.name)
    out_root = Path(out_root)
    (out_root / rel.parent).mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).parent / "_proto"
    rc = protoc.main(["grpc_tools.protoc", f"-I{root}", f"-I{include}", f"--python_out={out_root}",
                      f"--pyi_out={out_root}", str(rel)])
    if rc != 0:
        raise RuntimeError(f"protoc failed with exit code {rc} on {PROTO_PATH}")
    return out_root / rel.with_name("woundscan_msgs_pb2.py")


def main(argv: list[str]) -> int:
    if argv != ["generate"]:
        print("usage: python -m woundscan.acquisition.transport.schemas generate", file=sys.stderr)
        return 2
    import woundscan

    out = generate_proto(Path(woundscan.__file__).parent.parent)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
