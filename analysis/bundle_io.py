"""Reading a handoff bundle from disk with standard libraries only (json, plyfile).

The reader knows bundle format versions 1 and 2 (DESIGN.md "Handoff bundle"):

* version 2 ``cloud.ply`` carries, per point, ``label_tight`` (the detector's mask *before* the
  acquisition's inflation: 0 skin, ≥ 1 wound with its tissue class, −1 not seen by colour),
  ``tissue`` (tissue class, −1 not seen) and ``n_views`` (views whose scans contributed);
* version 1 has only the inflated ``label``: the analysis still runs, on that label, and says
  what is missing (the boundary then lies outside the wound by up to the inflation).

Every error names the file it is about; nothing here writes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.analysis.errors import AnalysisError

BUNDLE_FORMAT = "woundscan-bundle"
SUPPORTED_VERSIONS = (1, 2)
UNSEEN = -1


@dataclass
class BundleData:
    """What the measurement needs from a bundle. Points in the base frame, metres."""

    dir: Path
    manifest: dict[str, Any]
    format_version: int
    points: NDArray[np.float64]
    normals: NDArray[np.float64] | None
    colors: NDArray[np.uint8] | None
    wound_label: NDArray[np.int32]  # tight label (v2) or inflated label (v1): ≥ 1 wound, 0 skin, −1 unseen
    tissue: NDArray[np.int32]  # tissue class per point, −1 unknown
    n_views: NDArray[np.int32] | None
    voxel_size_m: float
    warnings: list[str] = field(default_factory=list)

    @property
    def scan_id(self) -> str:
        return str(self.manifest.get("scan_id", ""))


def _read_manifest(bundle: Path) -> dict[str, Any]:
    p = bundle / "manifest.json"
    if not bundle.is_dir():
        raise AnalysisError(f"{bundle}: not a directory (a bundle is the directory holding manifest.json)")
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AnalysisError(f"{p}: missing (not a woundscan bundle)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise AnalysisError(f"{p}: cannot read: {e}") from e
    except ValueError as e:
        raise AnalysisError(f"{p}: not valid JSON: {e}") from e
    if not isinstance(m, dict) or m.get("format") != BUNDLE_FORMAT:
        raise AnalysisError(f"{p}: format is {m.get('format') if isinstance(m, dict) else None!r}, "
                            f"expected {BUNDLE_FORMAT!r}")
    v = m.get("format_version")
    if not isinstance(v, int) or v not in SUPPORTED_VERSIONS:
        raise AnalysisError(f"{p}: format_version {v!r} is not supported (this analysis reads "
                            f"{', '.join(map(str, SUPPORTED_VERSIONS))})")
    return m


def read_ply(path: Path) -> NDArray:
    from plyfile import PlyData

    if not path.is_file():
        raise AnalysisError(f"{path}: missing (the bundle has no fused cloud; was the scan complete?)")
    try:
        with path.open("rb") as f:
            ply = PlyData.read(f)
        vertex = ply["vertex"].data
        _ = vertex[-1] if len(vertex) else None  # a truncated body fails here at the latest
    except AnalysisError:
        raise
    except Exception as e:  # plyfile raises PlyParseError, ValueError, KeyError, EOFError...
        raise AnalysisError(f"{path}: cannot read PLY ({type(e).__name__}: {e}); truncated or not a "
                            "vertex cloud") from e
    return vertex


def load_bundle(bundle_dir: str | Path) -> BundleData:
    """Read ``manifest.json`` and ``cloud.ply``; raise ``AnalysisError`` naming the file otherwise."""
    bundle = Path(bundle_dir)
    m = _read_manifest(bundle)
    version = int(m["format_version"])
    cloud_name = (m.get("cloud") or {}).get("file", "cloud.ply")
    path = bundle / cloud_name
    v = read_ply(path)
    names = set(v.dtype.names or ())
    missing = {"x", "y", "z"} - names
    if missing:
        raise AnalysisError(f"{path}: vertex properties {sorted(missing)} missing")
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    if len(pts) == 0:
        raise AnalysisError(f"{path}: the cloud is empty")
    if not np.isfinite(pts).all():
        raise AnalysisError(f"{path}: points contain NaN or infinite values")
    warnings: list[str] = []
    normals = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    else:
        warnings.append(f"{cloud_name}: no normals (undermining cannot be checked)")
    colors = None
    if {"red", "green", "blue"} <= names:
        colors = np.column_stack([v["red"], v["green"], v["blue"]]).astype(np.uint8)
    if "label_tight" in names:
        label = np.asarray(v["label_tight"], dtype=np.int32)
        if version < 2:
            warnings.append(f"{cloud_name}: label_tight in a version {version} bundle; used")
    elif "label" in names:
        label = np.asarray(v["label"], dtype=np.int32)
        warnings.append(f"bundle format {version}: {cloud_name} has no label_tight, the boundary follows the "
                        "inflated detection mask ('label') and lies outside the wound (perimeter, area and "
                        "volume read high)")
    else:
        raise AnalysisError(f"{path}: no 'label_tight' or 'label' vertex property (which points are wound?)")
    if "tissue" in names:
        tissue = np.asarray(v["tissue"], dtype=np.int32)
    else:
        tissue = np.where(label >= 1, label, np.where(label == 0, 0, UNSEEN)).astype(np.int32)
        warnings.append(f"{cloud_name}: no 'tissue' property; tissue classes taken from the wound label")
    n_views = np.asarray(v["n_views"], dtype=np.int32) if "n_views" in names else None
    if n_views is None:
        warnings.append(f"{cloud_name}: no 'n_views' property (how many views saw each point is unknown)")
    if not (label >= 1).any():
        raise AnalysisError(f"{path}: no wound points ({'label_tight' if 'label_tight' in names else 'label'} "
                            "≥ 1 nowhere): nothing to measure")
    voxel = float((m.get("cloud") or {}).get("voxel_size_m") or 0.001)
    return BundleData(bundle, m, version, pts, normals, colors, label, tissue, n_views, voxel, warnings)
