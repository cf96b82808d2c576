"""Several scans of one wound in one session, fused into one bundle (issue 20): ``merge``.

The first bundle is the reference: every other one is registered onto it on the periwound skin
(``register``: the robot pose as it is — valid when only the robot moved — FPFH + RANSAC, and the
wound frames as starts, then robust point-to-plane ICP), refused when the skin does not agree
(``check_same_wound``), and its cloud is moved into the reference's base frame. The clouds are
fused on the reference's voxel grid (positions, normals and colours averaged, the inflated label
the largest, the tight label and tissue by majority of the points that were seen, ``n_views``
summed) and written as a bundle of the *same format*: ``manifest.json`` (the reference's, with a
new scan id, every source's views — renumbered, their ``T_base_flange`` / ``T_base_scanner``
mapped into the reference frame, their ``views/NNN/`` files copied unchanged since a view's scan is
in its scanner frame — and a ``merge`` section with each source's transform and skin residuals)
and ``cloud.ply``. The sources' recordings stay with their bundles (named in ``merge.sources``).
``woundscan analyze`` then runs on the merged bundle as on any other.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.analysis.bundle_io import BundleData, read_ply, load_bundle
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.register import Registration, RegisterParams, check_same_wound, register

_DIR_MODE, _FILE_MODE = 0o700, 0o600


def quick_frame(d: BundleData) -> tuple[NDArray, NDArray, NDArray]:
    """Wound centre (mm), skin normal and wound length axis from the labels (no measurement)."""
    from scipy.spatial import cKDTree

    p = d.points * 1e3
    w = p[d.wound_label >= 1]
    c = w.mean(axis=0)
    dist, _ = cKDTree(w).query(p)
    ring = p[(d.wound_label == 0) & (dist > 2.0) & (dist < 15.0)]
    if len(ring) < 10:
        ring = p
    _, _, vt = np.linalg.svd(ring - ring.mean(axis=0), full_matrices=False)
    n = vt[2]
    if d.normals is not None and float(np.sum(d.normals[d.wound_label == 0] @ n)) < 0:
        n = -n
    wq = (w - c) - np.outer((w - c) @ n, n)
    _, _, wt = np.linalg.svd(wq, full_matrices=False)
    return c, n, wt[0]


def _mode(inv: NDArray, vals: NDArray, m: int) -> NDArray:
    """Per group: the most frequent value ≥ 0, else −1 (unseen)."""
    lo, hi = int(min(vals.min(), -1)), int(vals.max())
    k = hi - lo + 1
    cnt = np.bincount(inv * k + (vals - lo), minlength=m * k).reshape(m, k)
    seen = cnt[:, -lo:] if lo < 0 else cnt
    best = np.argmax(seen, axis=1)
    out = best.astype(np.int64)
    out[seen.sum(axis=1) == 0] = -1
    return out.astype(np.int32)


def fuse(clouds: list[NDArray], voxel_m: float) -> NDArray:
    """Fuse structured vertex arrays (same fields, already in one frame) on a voxel grid."""
    v = np.concatenate(clouds)
    names = v.dtype.names or ()
    p = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    keys = np.floor(p / voxel_m).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(cnt)
    out = np.zeros(m, dtype=v.dtype)

    def mean(a: NDArray) -> NDArray:
        return np.bincount(inv, a.astype(np.float64), m) / cnt

    for k in ("x", "y", "z"):
        out[k] = mean(v[k])
    if {"nx", "ny", "nz"} <= set(names):
        N = np.column_stack([mean(v[k]) for k in ("nx", "ny", "nz")])
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
        out["nx"], out["ny"], out["nz"] = N.T
    for k in ("red", "green", "blue", "intensity"):
        if k in names:
            out[k] = np.round(mean(v[k])).astype(out.dtype[k])
    if "label" in names:
        lab = np.full(m, np.iinfo(np.int32).min, np.int64)
        np.maximum.at(lab, inv, v["label"].astype(np.int64))
        out["label"] = lab
    for k in ("label_tight", "tissue"):
        if k in names:
            out[k] = _mode(inv, v[k].astype(np.int64), m)
    if "n_views" in names:
        out["n_views"] = np.bincount(inv, v["n_views"].astype(np.float64), m).astype(np.int64)
    return out


def _moved(vertex: NDArray, T: NDArray) -> NDArray:
    v = vertex.copy()
    p = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    v["x"], v["y"], v["z"] = p.T
    names = v.dtype.names or ()
    if {"nx", "ny", "nz"} <= set(names):
        n = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64) @ T[:3, :3].T
        v["nx"], v["ny"], v["nz"] = n.T
    return v


def merge(bundles: list[str | Path], out_dir: str | Path, *, reg_params: RegisterParams | None = None
          ) -> dict[str, Any]:
    """Register and fuse ``bundles`` (the first is the reference) into the bundle ``out_dir``;
    returns the merged manifest's ``merge`` section."""
    from plyfile import PlyData, PlyElement

    prm = reg_params or RegisterParams()
    paths = [Path(b) for b in bundles]
    if len(paths) < 2:
        raise AnalysisError("merge needs at least two bundles of the wound")
    if len({p.resolve() for p in paths}) != len(paths):
        raise AnalysisError("merge: the same bundle is given twice")
    out = Path(out_dir)
    if out.exists():
        raise AnalysisError(f"{out}: exists; merge writes a new bundle")
    if not out.parent.is_dir():
        raise AnalysisError(f"{out.parent}: output parent directory does not exist")
    data = [load_bundle(p) for p in paths]
    versions = {d.format_version for d in data}
    if len(versions) > 1:
        raise AnalysisError("bundles of different format versions (" + ", ".join(
            f"{d.dir}: {d.format_version}" for d in data) + "): merge writes one format")
    ref = data[0]
    frames = [quick_frame(d) for d in data]
    regs: list[Registration | None] = [None]
    for d, fr in zip(data[1:], frames[1:]):
        reg = register(ref, d, prm, frames=(frames[0], fr))
        check_same_wound(reg, prm, f"{ref.dir} and {d.dir}")
        regs.append(reg)
    clouds = []
    dtype = None
    for d, r in zip(data, regs):
        v = read_ply(d.dir / ((d.manifest.get("cloud") or {}).get("file", "cloud.ply")))
        if dtype is None:
            dtype = v.dtype
        v = np.asarray(v)
        common = [n for n in (dtype.names or ()) if n in (v.dtype.names or ())]
        w = np.zeros(len(v), dtype=dtype)
        for n in common:
            w[n] = v[n]
        if r is not None:
            w = _moved(w, r.T)
        clouds.append(w)
    fused = fuse(clouds, ref.voxel_size_m)

    ids = [d.scan_id for d in data]
    merged_id = "merged-" + hashlib.sha256("|".join(ids).encode()).hexdigest()[:12]
    man = json.loads(json.dumps(ref.manifest))
    man["scan_id"] = merged_id
    views: list[dict[str, Any]] = []
    copies: list[tuple[Path, str]] = []
    for si, (d, r) in enumerate(zip(data, regs)):
        T = np.eye(4) if r is None else r.T
        for vw in d.manifest.get("views") or []:
            e = json.loads(json.dumps(vw))
            old = int(e.get("index", 0))
            new = len(views)
            e["index"] = new
            e["merged_from"] = {"source": si, "scan_id": d.scan_id, "index": old}
            for k in ("T_base_flange", "T_base_scanner", "T_base_scanner_prior"):
                if e.get(k) is not None:
                    e[k] = (T @ np.asarray(e[k], dtype=np.float64)).tolist()
            files = {}
            for k, f in (e.get("files") or {}).items():
                files[k] = str(Path("views") / f"{new:03d}" / Path(f).name)
            e["files"] = files
            src_dir = d.dir / "views" / f"{old:03d}"
            if src_dir.is_dir():
                copies.append((src_dir, f"{new:03d}"))
            views.append(e)
    man["views"] = views
    man["cloud"] = {**(man.get("cloud") or {}), "file": "cloud.ply", "n_points": int(len(fused))}
    man["merge"] = {
        "reference": ids[0],
        "sources": [{"scan_id": d.scan_id, "bundle_format_version": d.format_version,
                     "end_time_utc": d.manifest.get("end_time_utc"),
                     "T_reference_source": (np.eye(4) if r is None else r.T).tolist(),
                     "registration": None if r is None else r.summary()} for d, r in zip(data, regs)],
        "method": "periwound skin (wound-labelled points and 4 mm around them left out), starts: robot pose, "
                  "FPFH + RANSAC, wound frames; point-to-plane ICP with a Tukey kernel; voxel fusion",
    }
    man.pop("report", None)
    man.pop("recording", None)

    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(mode=_DIR_MODE)
        (tmp / "views").mkdir(mode=_DIR_MODE)
        for src, name in copies:
            shutil.copytree(src, tmp / "views" / name)
        comments = [f"woundscan merged scan {merged_id} of {', '.join(ids)}", "frame base, unit m"]
        with open(tmp / "cloud.ply", "wb") as f:
            PlyData([PlyElement.describe(fused, "vertex")], text=False, byte_order="<", comments=comments).write(f)
        (tmp / "manifest.json").write_text(json.dumps(man, indent=1, allow_nan=False), encoding="utf-8")
        for root, dirs, fs in os.walk(tmp):
            for dd in dirs:
                os.chmod(Path(root) / dd, _DIR_MODE)
            for ff in fs:
                os.chmod(Path(root) / ff, _FILE_MODE)
        os.replace(tmp, out)
    except (OSError, ValueError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise AnalysisError(f"{out}: cannot write the merged bundle: {e}") from e
    return dict(man["merge"])
