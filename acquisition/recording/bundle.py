"""The handoff bundle (DESIGN.md "Fixed interfaces"): one directory per scan, standard formats only.

```
<out_dir>/
  manifest.json        format, scan id, times, software, config, calibration, termination reason,
                       volume of interest, per-view poses and files, sim section (bench only)
  recording.mcap       the scan's MCAP recording (written by woundscan.acquisition.recording.recorder)
  cloud.ply            fused 1 mm cloud cropped to the VOI: base frame, metres, float32 x y z,
                       nx ny nz, uchar red green blue, int label (inflated mask), and since format
                       2 int label_tight (the detector's mask before inflation), int tissue, int
                       n_views (views whose scans made the point)
  report.html          at-a-glance report (woundscan.acquisition.recording.report), images embedded
  views/NNN/scan.ply   the view's scan: *scanner optical frame*, metres, x y z [nx ny nz]
                       [intensity] [red green blue]; manifest views[i].T_base_scanner maps it to base
  views/NNN/color.png  vision-module colour image (RGB, 8 bit)
  views/NNN/depth.png  vision-module depth, uint16 millimetres, 0 = no data
  views/NNN/mask.png   wound detection mask (inflated), 0 / 255
  views/NNN/mask_tight.png  the detector's mask before inflation, 0 / 255 (format 2)
  views/NNN/tissue.png tissue labels per pixel (0 skin/background, 1 granulation, 2 fibrin,
                       3 necrosis), if the detector produced them
```

Labels everywhere follow the scene-file convention: 0 skin/background, 1 granulation, 2 fibrin,
3 necrosis (≥ 1 is wound); −1 in the cloud's label fields: no colour camera saw the point.
Format 2 only adds (fields, files, ``sim.ground_truth`` keys): a format-1 reader reads it. Everything is written incrementally and atomically (temp file +
rename), so a crash mid-scan leaves the views acquired so far and a manifest with
``"complete": false``. Files are 0600 and directories 0700 (patient data); names contain the
generated scan id and view numbers only. The methods do blocking file I/O: call them from a
worker thread (``asyncio.to_thread``), not the event loop.
"""

from __future__ import annotations

import functools
import io
import json
import logging
import os
import platform
import re
import secrets
import shutil
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from importlib import resources as importlib_resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from woundscan.core import files
from woundscan.core.errors import ConfigError, WoundscanError
from woundscan.core.transforms import check_T
from woundscan.core.types import Calibration
from woundscan.nbv.types import Box

log = logging.getLogger(__name__)

FORMAT = "woundscan-bundle"
FORMAT_VERSION = 2  # 2: cloud.ply label_tight / tissue / n_views, views/NNN/mask_tight.png
SCAN_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_SCAN_ID_RE = re.compile(SCAN_ID_PATTERN)
_DIR_MODE = files.DIR_MODE
LABELS = {0: "skin/background", 1: "granulation", 2: "fibrin", 3: "necrosis"}
UNSEEN_LABEL = -1
_VERSIONED_DISTRIBUTIONS = ("woundscan", "numpy", "scipy", "open3d", "opencv-python-headless", "pin", "coal",
                            "ruckig", "eclipse-zenoh", "mcap", "mcap-protobuf-support", "protobuf", "plyfile",
                            "pydantic", "onnxruntime", "scikit-learn")


class BundleError(WoundscanError):
    """The bundle cannot be written (I/O error, bad input). The message names the file or field."""


def new_scan_id(now: float | None = None) -> str:
    """A scan id that identifies nothing but the moment: UTC time plus random hex."""
    t = datetime.fromtimestamp(time.time() if now is None else now, tz=timezone.utc)
    return f"{t:%Y%m%dT%H%M%SZ}-{secrets.token_hex(3)}"


def software_versions() -> dict[str, Any]:
    out: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in _VERSIONED_DISTRIBUTIONS:
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = None
    out["soup"] = soup_list()
    return out


@functools.cache
def soup_list() -> list[dict[str, str]]:
    """The SOUP list shipped with the package (name, version, licence, purpose; from the lock)."""
    try:
        doc = json.loads(importlib_resources.files("woundscan").joinpath("soup.json").read_text("utf-8"))
        return [dict(entry) for entry in doc["distributions"]]
    except (OSError, ValueError, KeyError, TypeError) as e:  # a scan never fails for its inventory
        log.warning("SOUP list unavailable (woundscan/soup.json: %s)", e)
        return []


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, tz=timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def write_private(path: Path, data: bytes) -> None:
    """Atomically write ``data`` as an owner-only file; a failure is a ``BundleError`` naming the file."""
    try:
        files.write_private(path, data)
    except OSError as e:
        raise BundleError(f"{path}: cannot write: {e.strerror}") from e


def _make_private_dir(path: Path) -> None:
    try:
        path.mkdir(mode=_DIR_MODE, parents=True, exist_ok=True)
        os.chmod(path, _DIR_MODE)
    except OSError as e:
        raise BundleError(f"{path}: cannot create directory: {e.strerror}") from e


def _png(img: NDArray, name: str, *, rgb: bool) -> bytes:
    import cv2

    a = np.ascontiguousarray(img)
    if rgb:
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise BundleError(f"{name}: expected HxWx3 uint8 RGB, got {a.dtype} {a.shape}")
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim != 2:
        raise BundleError(f"{name}: expected a single-channel HxW image, got shape {a.shape}")
    ok, enc = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise BundleError(f"{name}: OpenCV could not encode {a.dtype} {a.shape} as PNG")
    return enc.tobytes()


def _ply_bytes(points: ArrayLike, *, normals=None, colors=None, labels=None, intensity=None,
               int_fields: dict[str, ArrayLike] | None = None, comments: list[str]) -> bytes:
    """Binary little-endian PLY vertex element via plyfile (Open3D's writer would drop ``label``)."""
    from plyfile import PlyData, PlyElement

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise BundleError(f"points: expected (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise BundleError("points: contain NaN or infinite values (pass the valid points only)")
    n = p.shape[0]
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols: dict[str, NDArray] = {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}
    if normals is not None:
        nm = np.asarray(normals, dtype=np.float32)
        if nm.shape != (n, 3):
            raise BundleError(f"normals: expected ({n}, 3), got {nm.shape}")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.update(nx=nm[:, 0], ny=nm[:, 1], nz=nm[:, 2])
    if intensity is not None:
        it = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if it.shape[0] != n:
            raise BundleError(f"intensity: expected {n} values, got {it.shape[0]}")
        fields.append(("intensity", "<f4"))
        cols["intensity"] = it
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (n, 3):
            raise BundleError(f"colors: expected ({n}, 3), got {c.shape}")
        if c.dtype != np.uint8:
            c = np.clip(np.rint(np.asarray(c, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols.update(red=c[:, 0], green=c[:, 1], blue=c[:, 2])
    if labels is not None:
        lb = np.asarray(labels).reshape(-1)
        if lb.shape[0] != n:
            raise BundleError(f"labels: expected {n} values, got {lb.shape[0]}")
        fields.append(("label", "<i4"))
        cols["label"] = lb.astype(np.int32)
    for name, values in (int_fields or {}).items():
        iv = np.asarray(values).reshape(-1)
        if iv.shape[0] != n:
            raise BundleError(f"{name}: expected {n} values, got {iv.shape[0]}")
        fields.append((name, "<i4"))
        cols[name] = iv.astype(np.int32)
    arr = np.empty(n, dtype=fields)
    for name, _ in fields:
        arr[name] = cols[name]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<", comments=comments).write(buf)
    return buf.getvalue()


@dataclass
class BundleCloud:
    """The fused model: N×3 points (base frame, m), optional N×3 colours (uint8 or 0..1), N×3
    normals and N labels (0 skin/background, 1 granulation, 2 fibrin, 3 necrosis; from the inflated
    mask), and for format 2 ``labels_tight`` (the same from the mask before inflation), ``tissue``
    (class seen, whether wound or not) and ``n_views``; −1 = no colour camera saw the point."""

    points: NDArray[np.float64]
    colors: NDArray | None = None
    normals: NDArray | None = None
    labels: NDArray | None = None
    labels_tight: NDArray | None = None
    tissue: NDArray | None = None
    n_views: NDArray | None = None

    @classmethod
    def from_open3d(cls, pcd: Any, labels: ArrayLike | None = None) -> "BundleCloud":
        return cls(np.asarray(pcd.points), np.asarray(pcd.colors) if pcd.has_colors() else None,
                   np.asarray(pcd.normals) if pcd.has_normals() else None,
                   None if labels is None else np.asarray(labels))


def _jsonable(config: Any) -> Any:
    if config is None:
        return None
    if hasattr(config, "model_dump"):
        return config.model_dump(mode="json")
    return json.loads(json.dumps(config, default=str))


class BundleWriter:
    """Writes one scan's bundle into ``out_dir`` (created 0700; must not hold another scan unless
    ``overwrite``, which only ever replaces a previous *woundscan bundle*)."""

    def __init__(self, out_dir: str | Path, scan_id: str, *, config: Any = None,
                 calibration: Calibration | None = None, voi: Box | None = None, sim: dict[str, Any] | None = None,
                 start_time: float | None = None, overwrite: bool = False) -> None:
        if not isinstance(scan_id, str) or not _SCAN_ID_RE.match(scan_id):
            raise ConfigError(f"scan id {scan_id!r}: must match {SCAN_ID_PATTERN} (use new_scan_id(); never "
                              "a patient identifier)")
        self.dir = Path(out_dir)
        self.scan_id = scan_id
        if self.dir.exists() and any(self.dir.iterdir()):
            previous = self.dir / "manifest.json"
            is_bundle = False
            if previous.is_file():
                try:
                    is_bundle = json.loads(previous.read_text()).get("format") == FORMAT
                except (OSError, ValueError):
                    is_bundle = False
            if not (overwrite and is_bundle):
                raise ConfigError(f"{self.dir}: output directory is not empty"
                                  + (" (pass overwrite to replace the previous bundle)" if is_bundle else ""))
            shutil.rmtree(self.dir)
        _make_private_dir(self.dir)
        _make_private_dir(self.dir / "views")
        self._views: list[dict[str, Any]] = []
        self._voi: Box | None = None
        self._timings: dict[str, float] = {}
        self._finished = False
        self._manifest: dict[str, Any] = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "scan_id": scan_id,
            "complete": False,
            "start_time": None,
            "start_time_utc": None,
            "end_time": None,
            "end_time_utc": None,
            "termination_reason": None,
            "software": software_versions(),
            "config": _jsonable(config),
            "calibration": calibration.to_dict() if calibration is not None else None,
            "volume_of_interest": None,
            "conventions": {
                "length_unit": "m", "depth_png_unit": "mm (uint16, 0 = no data)",
                "transforms": "T_a_b: 4x4 row-major, maps points from frame b to frame a",
                "optical_frames": "z forward, x right, y down",
                "cloud_frame": "base", "view_scan_frame": "scanner",
                "labels": {str(k): v for k, v in LABELS.items()},
                "label_unseen": UNSEEN_LABEL,
                "label_unseen_meaning": "cloud.ply label, label_tight, tissue: no colour camera saw the point",
                "cloud_fields": {
                    "label": "wound label from the inflated detection mask (tissue class >= 1 inside, 0 outside)",
                    "label_tight": "the same from the detector's mask before inflation (the wound's own edge)",
                    "tissue": "tissue class the colour views saw (0..3), wound or not",
                    "n_views": "number of views whose scans contributed to the point",
                },
            },
            "recording": "recording.mcap",
            "cloud": None,
            "report": None,
            "views": self._views,
            "timings_s": self._timings,
            "metrics": {},
        }
        if sim is not None:
            self._manifest["sim"] = _jsonable(sim)
        t0 = time.time() if start_time is None else float(start_time)
        self._manifest["start_time"] = t0
        self._manifest["start_time_utc"] = _iso(t0)
        if voi is not None:
            self.set_volume_of_interest(voi)
        self._write_manifest()

    # paths --------------------------------------------------------------------------------
    @property
    def recording_path(self) -> Path:
        """Where the scan's ``Recorder`` should write."""
        return self.dir / "recording.mcap"

    @property
    def manifest_path(self) -> Path:
        return self.dir / "manifest.json"

    @property
    def manifest(self) -> dict[str, Any]:
        return self._manifest

    # incremental content ------------------------------------------------------------------
    def set_volume_of_interest(self, voi: Box) -> None:
        lo, hi = np.asarray(voi.lo, dtype=np.float64), np.asarray(voi.hi, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise BundleError(f"volume of interest: need lo < hi (3-vectors), got lo={lo.tolist()} hi={hi.tolist()}")
        self._voi = Box(lo, hi)
        self._manifest["volume_of_interest"] = {"frame": "base", "lo": lo.tolist(), "hi": hi.tolist()}
        self._write_manifest_if_started()

    def add_timing(self, stage: str, seconds: float) -> None:
        """Accumulate wall time per pipeline stage (``detect``, ``move``, ``scan``, ``register``, ``plan``…)."""
        self._timings[stage] = self._timings.get(stage, 0.0) + float(seconds)

    def add_view(self, *, time_s: float, q_measured: ArrayLike, T_base_flange: ArrayLike,
                 T_base_scanner: ArrayLike, scan_points: ArrayLike, scan_normals: ArrayLike | None = None,
                 scan_intensity: ArrayLike | None = None, scan_colors: ArrayLike | None = None,
                 color: NDArray[np.uint8] | None = None, depth: NDArray[np.uint16] | None = None,
                 mask: NDArray | None = None, tissue: NDArray | None = None, mask_tight: NDArray | None = None,
                 T_base_scanner_prior: ArrayLike | None = None, registration: dict[str, Any] | None = None,
                 coverage: float | None = None, timings_s: dict[str, float] | None = None,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write one view's files, then the manifest (so the view survives a later crash).

        ``scan_points`` N×3 in the scanner optical frame (valid points only); ``T_base_scanner``
        is the pose after registration. ``color`` RGB uint8, ``depth`` uint16 mm, ``mask`` bool or
        uint8 (non-zero = wound), ``tissue`` uint8 labels. ``coverage`` (0..1) is the running
        coverage estimate after this view, shown in the report.
        """
        if self._finished:
            raise BundleError(f"{self.dir}: bundle already finished")
        index = len(self._views)
        rel = Path("views") / f"{index:03d}"
        vdir = self.dir / rel
        _make_private_dir(vdir)
        T_bf = check_T(T_base_flange, f"view {index}: T_base_flange")
        T_bs = check_T(T_base_scanner, f"view {index}: T_base_scanner")
        q = np.asarray(q_measured, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(q)):
            raise BundleError(f"view {index}: q_measured contains NaN/inf")
        pts = np.asarray(scan_points, dtype=np.float64)
        files: dict[str, str] = {}
        write_private(vdir / "scan.ply", _ply_bytes(
            pts, normals=scan_normals, colors=scan_colors, intensity=scan_intensity,
            comments=[f"woundscan view {index} of scan {self.scan_id}", "frame scanner (optical), unit m"]))
        files["scan"] = str(rel / "scan.ply")
        if color is not None:
            write_private(vdir / "color.png", _png(color, f"view {index}: color", rgb=True))
            files["color"] = str(rel / "color.png")
        if depth is not None:
            d = np.asarray(depth)
            if d.dtype != np.uint16:
                raise BundleError(f"view {index}: depth must be uint16 millimetres, got {d.dtype}")
            write_private(vdir / "depth.png", _png(d, f"view {index}: depth", rgb=False))
            files["depth"] = str(rel / "depth.png")
        if mask is not None:
            m = (np.asarray(mask) != 0).astype(np.uint8) * 255
            write_private(vdir / "mask.png", _png(m, f"view {index}: mask", rgb=False))
            files["mask"] = str(rel / "mask.png")
        if mask_tight is not None:
            m = (np.asarray(mask_tight) != 0).astype(np.uint8) * 255
            write_private(vdir / "mask_tight.png", _png(m, f"view {index}: mask_tight", rgb=False))
            files["mask_tight"] = str(rel / "mask_tight.png")
        if tissue is not None:
            t = np.asarray(tissue)
            if t.dtype != np.uint8:
                if t.min(initial=0) < 0 or t.max(initial=0) > 255:
                    raise BundleError(f"view {index}: tissue labels must fit uint8")
                t = t.astype(np.uint8)
            write_private(vdir / "tissue.png", _png(t, f"view {index}: tissue", rgb=False))
            files["tissue"] = str(rel / "tissue.png")
        entry: dict[str, Any] = {
            "index": index,
            "time": float(time_s),
            "time_utc": _iso(float(time_s)),
            "q_measured_rad": q.tolist(),
            "T_base_flange": T_bf.tolist(),
            "T_base_scanner": T_bs.tolist(),
            "T_base_scanner_prior": (check_T(T_base_scanner_prior, f"view {index}: T_base_scanner_prior").tolist()
                                     if T_base_scanner_prior is not None else None),
            "scan_frame": "scanner",
            "n_points": int(pts.shape[0]),
            "registration": _jsonable(registration),
            "coverage": None if coverage is None else float(coverage),
            "timings_s": {k: float(v) for k, v in (timings_s or {}).items()},
            "files": files,
        }
        if extra:
            entry["extra"] = _jsonable(extra)
        for stage, sec in (timings_s or {}).items():
            self.add_timing(stage, sec)
        self._views.append(entry)
        self._write_manifest()
        return entry

    # the end ------------------------------------------------------------------------------
    def finish(self, cloud: BundleCloud | Any, reason: str, *, labels: ArrayLike | None = None,
               end_time: float | None = None, voxel_size_m: float = 0.001, metrics: dict[str, Any] | None = None,
               report: bool = True) -> Path:
        """Write ``cloud.ply`` (cropped to the VOI), the report, and the manifest marked complete.

        ``cloud`` is a ``BundleCloud`` or an Open3D point cloud (then ``labels`` separately);
        ``voxel_size_m`` is recorded as the fusion's voxel size (the caller fused at it).
        Returns the manifest path.
        """
        if self._finished:
            raise BundleError(f"{self.dir}: bundle already finished")
        if not isinstance(cloud, BundleCloud):
            cloud = BundleCloud.from_open3d(cloud, labels)
        elif labels is not None:
            cloud.labels = np.asarray(labels)
        pts = np.asarray(cloud.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise BundleError(f"cloud.points: expected (N, 3), got {pts.shape}")
        keep = np.ones(pts.shape[0], bool)
        voi = self._voi
        if voi is not None:
            keep = voi.contains(pts)

        def crop(a):
            return None if a is None else np.asarray(a)[keep]

        extra = {name: crop(a) for name, a in (("label_tight", cloud.labels_tight), ("tissue", cloud.tissue),
                                               ("n_views", cloud.n_views)) if a is not None}
        write_private(self.dir / "cloud.ply", _ply_bytes(
            pts[keep], normals=crop(cloud.normals), colors=crop(cloud.colors), labels=crop(cloud.labels),
            int_fields=extra,
            comments=[f"woundscan fused cloud of scan {self.scan_id}", "frame base, unit m",
                      f"voxel {voxel_size_m} m, cropped to the volume of interest"]))
        self._manifest["cloud"] = {
            "file": "cloud.ply", "frame": "base", "voxel_size_m": float(voxel_size_m),
            "n_points": int(keep.sum()), "n_points_before_crop": int(pts.shape[0]),
            "cropped_to_volume_of_interest": voi is not None,
            "properties": ["x", "y", "z"] + (["nx", "ny", "nz"] if cloud.normals is not None else [])
            + (["red", "green", "blue"] if cloud.colors is not None else [])
            + (["label"] if cloud.labels is not None else []) + list(extra),
        }
        if metrics:
            self._manifest["metrics"].update(_jsonable(metrics))
        self._set_end(reason, end_time)
        self._manifest["complete"] = True
        self._finished = True
        if report:
            try:
                from woundscan.acquisition.recording.report import write_report

                self._manifest["report"] = write_report(self.dir, self._manifest).name
            except Exception as e:  # the data matter more than their summary: never lose the bundle over it
                log.exception("bundle: report failed")
                self._manifest["report"] = None
                self._manifest["report_error"] = f"{type(e).__name__}: {e}"
        self._write_manifest()
        return self.manifest_path

    def close_incomplete(self, reason: str, *, end_time: float | None = None) -> Path:
        """End a scan that has no fused model (fault, abort before the first view): the views so far
        stay, the manifest records the reason and ``"complete": false``."""
        if self._finished:
            raise BundleError(f"{self.dir}: bundle already finished")
        self._set_end(reason, end_time)
        self._finished = True
        self._write_manifest()
        return self.manifest_path

    def _set_end(self, reason: str, end_time: float | None) -> None:
        if not isinstance(reason, str) or not reason:
            raise BundleError("termination reason must be a non-empty string")
        t1 = time.time() if end_time is None else float(end_time)
        self._manifest["end_time"] = t1
        self._manifest["end_time_utc"] = _iso(t1)
        self._manifest["termination_reason"] = reason

    def _write_manifest_if_started(self) -> None:
        if self.manifest_path.exists():
            self._write_manifest()

    def _write_manifest(self) -> None:
        try:
            data = json.dumps(self._manifest, indent=1, allow_nan=False).encode()
        except ValueError as e:
            raise BundleError(f"{self.manifest_path}: a value is not finite JSON: {e}") from e
        write_private(self.manifest_path, data)


def load_manifest(bundle_dir: str | Path) -> dict[str, Any]:
    """Read ``manifest.json`` (plain JSON; a convenience, a user needs no woundscan code for it)."""
    p = Path(bundle_dir) / "manifest.json"
    try:
        m = json.loads(p.read_text())
    except FileNotFoundError:
        raise BundleError(f"{p}: no manifest (not a bundle)") from None
    except ValueError as e:
        raise BundleError(f"{p}: not valid JSON: {e}") from e
    if m.get("format") != FORMAT:
        raise BundleError(f"{p}: not a {FORMAT} manifest")
    if int(m.get("format_version", 0)) > FORMAT_VERSION:
        raise BundleError(f"{p}: format version {m['format_version']} is newer than this woundscan "
                          f"({FORMAT_VERSION})")
    return m


if __name__ == "__main__":  # a quick look at a bundle from the shell
    print(json.dumps(load_manifest(sys.argv[1]), indent=1))
