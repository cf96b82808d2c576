"""``analyze(bundle)``: read, measure, write ``BUNDLE/analysis/`` (or ``out``) — all or nothing.

Everything is computed and encoded in memory first; the files then go into a private temporary
directory beside the target (0700, files 0600, each fsynced) which is renamed into place, so a
reader sees the previous analysis or the new one, never half of one, and an error leaves nothing.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import numpy as np

from woundscan.analysis.bundle_io import load_bundle
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.measure import MeasureParams, Result, measure

FORMAT = "woundscan-analysis"
FORMAT_VERSION = 1
_DIR_MODE, _FILE_MODE = 0o700, 0o600
STAGES = ("read bundle", "measure", "pictures and report", "write")

_UNIT_KEYS = ("perimeter_mm", "area_mm2", "wound_surface_area_mm2", "projected_area_mm2", "volume_mm3",
              "volume_grid_mm3", "max_depth_mm", "mean_depth_mm", "length_mm", "width_mm", "lid_fit_rms_mm",
              "bed_measured_fraction", "bed_colour_fraction")


@dataclass
class Analysis:
    out_dir: Path
    document: dict[str, Any]
    result: Result


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _ply(vertices_m: np.ndarray, triangles: np.ndarray | None, extra: dict[str, np.ndarray], comment: str) -> bytes:
    from plyfile import PlyData, PlyElement

    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(k, "<f4" if v.dtype.kind == "f" else "<i4")
                                                          for k, v in extra.items()]
    arr = np.empty(len(vertices_m), dtype=fields)
    arr["x"], arr["y"], arr["z"] = vertices_m.T
    for k, v in extra.items():
        arr[k] = v
    elements = [PlyElement.describe(arr, "vertex")]
    if triangles is not None:
        faces = np.empty(len(triangles), dtype=[("vertex_indices", "i4", (3,))])
        faces["vertex_indices"] = triangles
        elements.append(PlyElement.describe(faces, "face"))
    buf = io.BytesIO()
    PlyData(elements, text=False, byte_order="<", comments=[comment, "frame base, unit m"]).write(buf)
    return buf.getvalue()


def _refinement_doc(ref: dict[str, Any]) -> dict[str, Any]:
    """How far the geometry moved the colour label's rim (mm; signed: + outward), what decided it,
    the error terms the boundary uncertainty is made of, and the colour-only figures beside."""
    out: dict[str, Any] = {}
    for k, v in ref.items():
        if isinstance(v, dict):
            out[k] = {kk: float(vv) for kk, vv in v.items()}
        elif isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            out[k] = float(v)
        else:
            out[k] = v
    return out


def measurement_document(data, r: Result, prm: MeasureParams) -> dict[str, Any]:
    values, unc = r.values, r.uncertainty
    def _num(x: float | None) -> float | None:
        return None if x is None else float(x)

    meas: dict[str, dict[str, float | None]] = {
        k: {"value": _num(values.get(k)), "uncertainty": _num(unc.get(k))} for k in _UNIT_KEYS if k in values}
    f = r.frame
    m = data.manifest
    label_name = 'tight' if data.format_version >= 2 else 'inflated (format 1)'
    ref = r.diagnostics.get("boundary_refinement") or {"method": prm.boundary}
    if ref.get("method") == "geometry":
        how = (f"Boundary from the {label_name} wound label, moved along its normals to the lip where the surface "
               f"leaves the virtual skin (an active contour on depth below the skin, within ±{prm.refine_band_mm:g} mm "
               f"per pass; mean move {ref['mean_move_mm']:.2f} mm, max {ref['max_move_mm']:.2f} mm; the geometry "
               f"decided {ref['geometric_share']:.0%} of the rim, the colour label the rest)")
    else:
        how = f"Boundary from the {label_name} wound label (colour only)"
    summary = (f"{how}, low-passed at {prm.boundary_cutoff_mm:g} mm; virtual skin: {prm.lid}; volume by signed tetrahedra "
               "of the closed lid + bed surface (grid integration as cross-check); uncertainties from the boundary "
               f"moved by ±{r.params['boundary_error_mm']:.2f} mm (on average along the rim), the lid fit residual and "
               "the two volume methods.")
    doc: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "bundle": {"scan_id": data.scan_id, "format_version": data.format_version,
                   "end_time_utc": m.get("end_time_utc"), "complete": m.get("complete")},
        "software": {d: _version(d) for d in ("woundscan", "numpy", "scipy", "matplotlib", "contourpy", "plyfile")},
        "measurements": meas,
        "boundary_refinement": _refinement_doc(ref),
        "tissue_area_fraction": r.tissue_area_fraction,
        "flags": r.flags,
        "notes": r.notes,
        "method": {"summary": summary, **r.params},
        "wound_plane": {"frame": "base", "origin_m": (f.origin / 1e3).tolist(), "normal": f.n.tolist(),
                        "e1_length_axis": f.e1.tolist(), "e2": f.e2.tolist()},
        "deepest_point_base_m": (f.to_base(r.deepest_local[None, :])[0] / 1e3).tolist(),
        "files": {"wound": "wound.ply", "lid": "lid.ply", "boundary": "boundary.json",
                  "observation": "observation.json", "report": "analysis.html"},
    }
    truth = (m.get("sim") or {}).get("ground_truth") or {}
    if truth:  # after the measurement and apart from it: the bench's errors, for reporting
        cmp = {}
        for k, t in truth.items():
            v = meas[k]["value"] if k in meas else None
            if isinstance(t, (int, float)) and v is not None:
                cmp[k] = {"truth": float(t), "measured": v,
                          "error_pct": None if t == 0 else 100.0 * (v - float(t)) / float(t)}
        doc["sim_comparison"] = cmp
    return doc


def write_dir(target: Path, files: dict[str, bytes]) -> None:
    parent = target.parent
    if not parent.is_dir():
        raise AnalysisError(f"{parent}: output parent directory does not exist")
    tmp = parent / f".{target.name}.tmp-{os.getpid()}"
    old = parent / f".{target.name}.old-{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(mode=_DIR_MODE)
        os.chmod(tmp, _DIR_MODE)
        for name, data in files.items():
            fd = os.open(tmp / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), _FILE_MODE)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
        if target.exists():
            os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not target.exists():
            os.replace(old, target)
        raise AnalysisError(f"{target}: cannot write the analysis: {e.strerror or e}") from e


def analyze(bundle_dir: str | Path, out_dir: str | Path | None = None, params: MeasureParams | None = None,
            progress: Callable[[int, str, str], None] | None = None) -> Analysis:
    """Analyse one bundle and write its ``analysis/`` directory. ``progress(stage_index, stage, detail)``."""
    from woundscan.analysis.fhir import observation
    from woundscan.analysis.report import write_html

    say = progress or (lambda i, s, d: None)
    prm = params or MeasureParams()
    bundle = Path(bundle_dir)
    t0 = time.perf_counter()
    say(0, STAGES[0], str(bundle))
    data = load_bundle(bundle)
    say(1, STAGES[1], f"{len(data.points)} points, format {data.format_version}")
    r = measure(data, prm, progress=lambda d: say(1, STAGES[1], d))
    doc = measurement_document(data, r, prm)
    say(2, STAGES[2], "depth map, tissue map, cross-section")
    f = r.frame
    to_m = lambda q: f.to_base(q) / 1e3  # noqa: E731
    files = {
        "wound.ply": _ply(to_m(r.bed.vertices), r.bed.triangles, {"depth_mm": r.bed_depth.astype(np.float32)},
                          f"woundscan wound bed of scan {data.scan_id}"),
        "lid.ply": _ply(to_m(r.lid.vertices), r.lid.triangles, {}, f"woundscan virtual skin ({prm.lid}) of scan "
                        f"{data.scan_id}"),
        "boundary.json": json.dumps({
            "format": FORMAT, "format_version": FORMAT_VERSION, "frame": "base", "unit": "m", "closed": True,
            "points": to_m(r.rim).tolist(), "estimated_error_mm": r.params["boundary_error_mm"],
            "perimeter_mm": r.values["perimeter_mm"], "open_in_cloud": r.flags["boundary_open"]}, indent=1).encode(),
    }
    software = f"woundscan {doc['software'].get('woundscan') or ''}".strip()
    obs = observation(doc, scan_id=data.scan_id, effective=data.manifest.get("end_time_utc"), flags=r.flags,
                      software=software)
    files["observation.json"] = json.dumps(obs, indent=1).encode()
    files["analysis.html"] = write_html(doc, r)
    doc["timings_s"] = {"total": time.perf_counter() - t0}
    try:
        files["measurements.json"] = json.dumps(doc, indent=1, allow_nan=False).encode()
    except ValueError as e:
        raise AnalysisError(f"measurements.json: a value is not finite ({e}); nothing written") from e
    target = Path(out_dir) if out_dir is not None else bundle / "analysis"
    say(3, STAGES[3], str(target))
    write_dir(target, files)
    return Analysis(target, doc, r)


# --- handoff: complete bundles under a directory, each analysed once -------------------------

def complete_bundles(root: str | Path) -> list[Path]:
    """Bundles under ``root`` (``root`` itself, or its immediate subdirectories) whose manifest says
    complete, oldest first by name (scan ids sort by time). A bundle still being written has no
    manifest or ``complete: false`` (the daemon writes the manifest last, atomically)."""
    root = Path(root)
    cands = [root] if (root / "manifest.json").is_file() else sorted(p for p in root.iterdir() if p.is_dir()
                                                                     and not p.name.startswith("."))
    out = []
    for p in cands:
        try:
            m = json.loads((p / "manifest.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(m, dict) and m.get("complete") is True:
            out.append(p)
    return out


def existing_analysis(bundle: str | Path) -> dict[str, Any] | None:
    """``BUNDLE/analysis/measurements.json`` if it is a finished analysis of this very bundle (same scan
    id, this format), else None: the marker that makes ``--watch`` idempotent."""
    bundle = Path(bundle)
    try:
        doc = json.loads((bundle / "analysis" / "measurements.json").read_text())
        scan_id = json.loads((bundle / "manifest.json").read_text()).get("scan_id")
    except (OSError, ValueError):
        return None
    if (isinstance(doc, dict) and doc.get("format") == FORMAT and doc.get("format_version") == FORMAT_VERSION
            and (doc.get("bundle") or {}).get("scan_id") == scan_id):
        return doc
    return None


def result_summary(doc: dict[str, Any]) -> dict[str, Any]:
    """What a station's monitor shows of an analysis: values and uncertainties (unit in the key), flags raised."""
    meas = doc.get("measurements") or {}
    return {"scan_id": (doc.get("bundle") or {}).get("scan_id", ""), "format_version": doc.get("format_version", 0),
            "values": {k: m["value"] for k, m in meas.items() if m.get("value") is not None},
            "uncertainty": {k: m["uncertainty"] for k, m in meas.items() if m.get("uncertainty") is not None},
            "flags": sorted(k for k, on in (doc.get("flags") or {}).items() if on)}
