"""Two visits of one wound (issue 20): ``compare(OLD, NEW)``.

Both bundles are measured as ``woundscan analyze`` does (read-only: nothing is written into them),
the NEW model is aligned onto the OLD one on the periwound skin (``register``), and the output
(format ``woundscan-comparison``) holds the change of each measurement, the percentage area
reduction, the tissue composition change and a signed depth-change map in the OLD wound frame:
the top surface of each visit as a height over the OLD skin plane, NEW − OLD (> 0: filled in,
< 0: deepened), only where both visits measured. A wound identifier, when given, is the
clinician's system's opaque key (checked: no spaces, no personal data shape); nothing else of the
patient is stored.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.analysis.bundle_io import BundleData, load_bundle
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.measure import MeasureParams, Result, measure
from woundscan.analysis.register import Registration, RegisterParams, check_same_wound, register

FORMAT = "woundscan-comparison"
FORMAT_VERSION = 1
CHANGE_KEYS = ("perimeter_mm", "area_mm2", "volume_mm3", "max_depth_mm", "mean_depth_mm", "length_mm", "width_mm")
_WOUND_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,63}$")


def check_wound_id(wid: str | None) -> str | None:
    if wid is None:
        return None
    if not _WOUND_ID.match(wid):
        raise AnalysisError(f"--wound-id {wid!r}: an opaque identifier from the clinician's system (letters, digits, "
                            ". _ : -; at most 64; no spaces) — never a name, bed or record number")
    return wid


@dataclass
class Visit:
    data: BundleData
    result: Result

    @property
    def values(self) -> dict[str, float | None]:
        return self.result.values


@dataclass
class Comparison:
    document: dict[str, Any]
    registration: Registration
    old: Visit
    new: Visit
    grid: dict[str, NDArray]  # u, v (mm, OLD wound frame), change (mm, NaN unmeasured), origin/e1/e2/n


def _visit(d: BundleData, prm: MeasureParams) -> Visit:
    return Visit(d, measure(d, prm))


def _frame_tuple(v: Visit) -> tuple[NDArray, NDArray, NDArray]:
    f = v.result.frame
    rim = v.result.rim
    c = f.to_base(np.array([[rim[:, 0].mean(), rim[:, 1].mean(), rim[:, 2].mean()]]))[0]
    return c, f.n.copy(), f.e1.copy()


def _top_surface(q: NDArray, u: NDArray, v: NDArray, cell: float, reach: float) -> NDArray:
    """Height of the top surface of local points ``q`` (mm) on the grid (u, v): linear over the
    Delaunay of the points that are highest within ``cell``-size bins; NaN where no point lies
    within ``reach`` in the plane."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import cKDTree

    ij = np.floor(q[:, :2] / cell).astype(np.int64)
    key = ij[:, 0] * 1_000_003 + ij[:, 1]
    order = np.lexsort((q[:, 2], key))
    last = np.r_[key[order][1:] != key[order][:-1], True]
    top = q[order[last]]
    # a point well below a neighbouring top point is seen through an opening (undermined pocket)
    d, nn = cKDTree(top[:, :2]).query(top[:, :2], k=6, distance_upper_bound=1.5 * cell)
    hi = np.where(np.isfinite(d), top[np.minimum(nn, len(top) - 1), 2], -np.inf).max(axis=1)
    top = top[hi - top[:, 2] < 1.5]
    U, V = np.meshgrid(u, v)
    g = np.column_stack([U.ravel(), V.ravel()])
    h = LinearNDInterpolator(top[:, :2], top[:, 2])(g)
    dist, _ = cKDTree(top[:, :2]).query(g, distance_upper_bound=reach)
    h[~np.isfinite(dist)] = np.nan
    return h.reshape(U.shape)


def depth_change_map(old: Visit, new: Visit, T_old_new: NDArray, *, step_mm: float = 0.5, margin_mm: float = 5.0,
                     max_slope: float = 1.0) -> dict[str, NDArray]:
    """NEW − OLD top-surface height on a grid in the OLD wound frame, inside either visit's edge.
    Cells where either surface is steeper than ``max_slope`` (a wall: a height there mostly measures
    where the wall stands, and a 1 mm voxel model does not place it to a tenth of a millimetre) or
    where either visit has no point within 1.5 mm are left unmeasured (NaN)."""
    from matplotlib.path import Path as MplPath

    f = old.result.frame
    po = old.data.points * 1e3
    pn = (new.data.points @ T_old_new[:3, :3].T + T_old_new[:3, 3]) * 1e3
    qo, qn = f.to_local(po), f.to_local(pn)
    rim_o = old.result.rim[:, :2]
    rim_n = f.to_local(new.result.frame.to_base(new.result.rim) @ T_old_new[:3, :3].T + T_old_new[:3, 3] * 1e3)[:, :2]
    lo = np.minimum(rim_o.min(axis=0), rim_n.min(axis=0)) - margin_mm
    hi = np.maximum(rim_o.max(axis=0), rim_n.max(axis=0)) + margin_mm
    u = np.arange(lo[0], hi[0] + step_mm, step_mm)
    v = np.arange(lo[1], hi[1] + step_mm, step_mm)
    near = lambda q: q[(q[:, 0] > lo[0] - 5) & (q[:, 0] < hi[0] + 5) & (q[:, 1] > lo[1] - 5)  # noqa: E731
                       & (q[:, 1] < hi[1] + 5)]
    ho = _top_surface(near(qo), u, v, 0.5, 1.5)
    hn = _top_surface(near(qn), u, v, 0.5, 1.5)
    U, V = np.meshgrid(u, v)
    g = np.column_stack([U.ravel(), V.ravel()])
    in_wound = (MplPath(rim_o).contains_points(g) | MplPath(rim_n).contains_points(g)).reshape(U.shape)
    slope = np.fmax(*(np.hypot(*np.gradient(h, step_mm)) for h in (ho, hn)))
    change = np.where(in_wound & (slope <= max_slope), hn - ho, np.nan)
    return {"slope": slope, "u": u, "v": v, "change": change, "old_height": ho, "new_height": hn, "in_wound": in_wound,
            "origin_mm": f.origin, "e1": f.e1, "e2": f.e2, "n": f.n}


def _change_picture(grid: dict[str, NDArray], old: Visit, new_rim_local: NDArray) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ch = grid["change"]
    lim = float(np.nanpercentile(np.abs(ch), 98)) if np.isfinite(ch).any() else 1.0
    fig, ax = plt.subplots(figsize=(6.4, 5.0), dpi=110)
    im = ax.pcolormesh(grid["u"], grid["v"], ch, cmap="RdBu", vmin=-max(lim, 0.5), vmax=max(lim, 0.5),
                       shading="auto")
    r = old.result.rim
    ax.plot(np.r_[r[:, 0], r[:1, 0]], np.r_[r[:, 1], r[:1, 1]], "k-", lw=1.2, label="edge at the earlier visit")
    ax.plot(np.r_[new_rim_local[:, 0], new_rim_local[:1, 0]], np.r_[new_rim_local[:, 1], new_rim_local[:1, 1]],
            "k--", lw=1.2, label="edge now")
    ax.set_aspect("equal")
    ax.set_xlabel("along the wound's length (mm)")
    ax.set_ylabel("across (mm)")
    ax.set_title("Depth change: blue filled in, red deepened (mm)")
    fig.colorbar(im, ax=ax, label="surface rise since the earlier visit (mm)")
    ax.legend(loc="lower right", fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _html(doc: dict[str, Any], png: bytes) -> bytes:
    import base64
    import html

    e = html.escape
    rows = "".join(
        f"<tr><td>{e(k)}</td><td class=num>{c['old']:.1f}</td><td class=num>{c['new']:.1f}</td>"
        f"<td class=num>{c['change']:+.1f} ± {c['uncertainty']:.1f}</td>"
        f"<td class=num>{'' if c['change_pct'] is None else format(c['change_pct'], '+.1f') + ' %'}</td></tr>"
        for k, c in doc["changes"].items())
    tis = "".join(f"<tr><td>{e(k)}</td><td class=num>{c['old']:.0%}</td><td class=num>{c['new']:.0%}</td>"
                  f"<td class=num>{c['change_points']:+.1f} points</td></tr>" for k, c in doc["tissue_change"].items())
    d = doc["depth_change"]
    reg = doc["registration"]
    notes = "".join(f"<li>{e(n)}</li>" for n in doc["notes"])
    body = (f"<h1>Wound comparison</h1><p>wound {e(str(doc.get('wound_id') or '(no identifier given)'))}: "
            f"scan {e(doc['old']['scan_id'])} ({e(str(doc['old']['time']))}) → {e(doc['new']['scan_id'])} "
            f"({e(str(doc['new']['time']))})</p>"
            f"<p class=big>Area reduction: {doc['area_reduction_pct']:.1f} %</p>"
            "<table><tr><th>value</th><th>earlier</th><th>now</th><th>change</th><th>%</th></tr>" + rows + "</table>"
            "<h2>Tissue (share of the bed)</h2><table><tr><th>tissue</th><th>earlier</th><th>now</th><th>change</th>"
            "</tr>" + tis + "</table>"
            f"<h2>Depth change</h2><p>measured by both visits over {d['measured_area_mm2']:.0f} mm²: filled in "
            f"{d['filled_volume_mm3']:.0f} mm³, deepened {d['deepened_volume_mm3']:.0f} mm³, mean "
            f"{d['mean_mm']:+.2f} mm</p><img alt='depth change' src='data:image/png;base64,"
            f"{base64.b64encode(png).decode()}'>"
            f"<h2>Alignment</h2><p>on the periwound skin: {reg['skin_rms_mm']:.2f} mm RMS, "
            f"{reg['skin_fitness']:.0%} within 1.5 mm (start: {e(reg['start'])})</p><ul>{notes}</ul>")
    return ("<!doctype html><html><head><meta charset=utf-8><title>woundscan comparison</title><style>"
            "body{font-family:sans-serif;max-width:60em;margin:2em auto}td,th{padding:2px 8px}"
            ".num{text-align:right}.big{font-size:1.4em}</style></head><body>" + body + "</body></html>").encode()


def compare(old_dir: str | Path, new_dir: str | Path, *, wound_id: str | None = None,
            params: MeasureParams | None = None, reg_params: RegisterParams | None = None) -> Comparison:
    prm = params or MeasureParams()
    rprm = reg_params or RegisterParams()
    wound_id = check_wound_id(wound_id)
    if Path(old_dir).resolve() == Path(new_dir).resolve():
        raise AnalysisError(f"{old_dir}: the same bundle twice; a comparison needs two visits")
    od, nd = load_bundle(old_dir), load_bundle(new_dir)  # raises for no wound / unreadable
    if od.format_version != nd.format_version:
        raise AnalysisError(f"{old_dir} is bundle format {od.format_version}, {new_dir} format "
                            f"{nd.format_version}: a comparison needs bundles of one format version "
                            "(re-export the older one)")
    old, new = _visit(od, prm), _visit(nd, prm)
    r = register(old.data, new.data, rprm, frames=(_frame_tuple(old), _frame_tuple(new)))
    check_same_wound(r, rprm, f"{old_dir} and {new_dir}")
    T = r.T
    grid = depth_change_map(old, new, T)
    ch = grid["change"]
    ok = np.isfinite(ch)
    cell = float((grid["u"][1] - grid["u"][0]) * (grid["v"][1] - grid["v"][0]))
    changes: dict[str, Any] = {}
    for k in CHANGE_KEYS:
        a, b = old.values.get(k), new.values.get(k)
        if a is None or b is None:
            continue
        ua = old.result.uncertainty.get(k) or 0.0
        ub = new.result.uncertainty.get(k) or 0.0
        changes[k] = {"old": float(a), "new": float(b), "change": float(b - a),
                      "uncertainty": float(np.hypot(ua, ub)),
                      "change_pct": None if a == 0 else float(100.0 * (b - a) / a)}
    area_red = -changes["area_mm2"]["change_pct"]
    ba_old = float(old.values["wound_surface_area_mm2"] or 0.0)
    ba_new = float(new.values["wound_surface_area_mm2"] or 0.0)
    tissue = {}
    for k in old.result.tissue_area_fraction:
        so, sn = old.result.tissue_area_fraction[k], new.result.tissue_area_fraction.get(k, 0.0)
        tissue[k] = {"old": so, "new": sn, "change_points": 100.0 * (sn - so), "old_area_mm2": so * ba_old,
                     "new_area_mm2": sn * ba_new, "area_change_mm2": sn * ba_new - so * ba_old}
    notes = []
    if r.weak_axes:
        notes.append(f"the periwound skin constrains the alignment weakly along {len(r.weak_axes)} direction(s) "
                     "(a nearly cylindrical patch); the skin's remaining shape held it")
    for tag, v in (("earlier", old), ("now", new)):
        raised = [k for k, on in v.result.flags.items() if on]
        if raised:
            notes.append(f"{tag}: quality flags {', '.join(raised)}")
    f = old.result.frame

    def when(v: Visit) -> Any:
        return v.data.manifest.get("end_time_utc") or v.data.manifest.get("start_time_utc")

    doc: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "wound_id": wound_id,
        "old": {"scan_id": old.data.scan_id, "time": when(old), "bundle_format_version": old.data.format_version},
        "new": {"scan_id": new.data.scan_id, "time": when(new), "bundle_format_version": new.data.format_version},
        "changes": changes,
        "area_reduction_pct": float(area_red),
        "tissue_change": tissue,
        "depth_change": {
            "sign": "new surface height minus old along the earlier visit's skin normal: > 0 filled in, < 0 deepened",
            "frame": "earlier visit's wound frame (base frame of the earlier bundle)",
            "origin_base_m": (f.origin / 1e3).tolist(), "e1": f.e1.tolist(), "e2": f.e2.tolist(), "n": f.n.tolist(),
            "step_mm": float(grid["u"][1] - grid["u"][0]), "max_slope": 1.0,
            "measured_share_of_wound": float(ok.sum() / max(int(grid["in_wound"].sum()), 1)),
            "measured_area_mm2": float(ok.sum() * cell),
            "mean_mm": float(np.mean(ch[ok])) if ok.any() else 0.0,
            "filled_volume_mm3": float(np.sum(np.clip(ch[ok], 0, None)) * cell),
            "deepened_volume_mm3": float(-np.sum(np.clip(ch[ok], None, 0)) * cell),
            "max_filled_mm": float(np.max(ch[ok])) if ok.any() else 0.0,
            "max_deepened_mm": float(-np.min(ch[ok])) if ok.any() else 0.0,
            "file": "depth_change.npz", "picture": "depth_change.png"},
        "registration": r.summary(),
        "notes": notes,
        "files": {"comparison": "comparison.json", "depth_change": "depth_change.npz", "picture": "depth_change.png",
                  "report": "comparison.html"},
    }
    truth_o = (old.data.manifest.get("sim") or {}).get("ground_truth") or {}
    truth_n = (new.data.manifest.get("sim") or {}).get("ground_truth") or {}
    if truth_o and truth_n:  # bench only, after and apart from the measurement
        sim = {}
        for k in ("perimeter_mm", "area_mm2", "volume_mm3", "max_depth_mm"):
            if k in changes and isinstance(truth_o.get(k), (int, float)) and isinstance(truth_n.get(k), (int, float)):
                t_pct = 100.0 * (truth_n[k] - truth_o[k]) / truth_o[k]
                sim[k] = {"truth_change_pct": t_pct, "measured_change_pct": changes[k]["change_pct"],
                          "error_points": changes[k]["change_pct"] - t_pct}
        doc["sim_comparison"] = sim
    return Comparison(doc, r, old, new, grid)


def write_comparison(c: Comparison, out_dir: str | Path) -> Path:
    from woundscan.analysis.run import write_dir

    T = c.registration.T
    new_rim = c.old.result.frame.to_local(c.new.result.frame.to_base(c.new.result.rim) @ T[:3, :3].T
                                          + T[:3, 3] * 1e3)[:, :2]
    png = _change_picture(c.grid, c.old, new_rim)
    buf = io.BytesIO()
    arrays: dict[str, Any] = {k: np.asarray(v) for k, v in c.grid.items()}
    np.savez_compressed(buf, **arrays)
    try:
        doc_bytes = json.dumps(c.document, indent=1, allow_nan=False).encode()
    except ValueError as e:
        raise AnalysisError(f"comparison.json: a value is not finite ({e}); nothing written") from e
    files = {"comparison.json": doc_bytes, "depth_change.npz": buf.getvalue(), "depth_change.png": png,
             "comparison.html": _html(c.document, png)}
    target = Path(out_dir)
    write_dir(target, files)
    return target
