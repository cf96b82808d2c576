"""A wound's visits as a series (issue 20): ``series([BUNDLE, ...])``.

Each bundle's measurement is read from ``BUNDLE/analysis/measurements.json`` when that exists
(format ``woundscan-analysis``), else measured in memory (nothing is written into the bundle). The
visits are ordered by scan end time; the output is a picture of area, volume, depth and tissue
shares over time with 1-sigma error bars in ``series.html``, ``series.json``, and ``fhir_bundle.json``:
a FHIR R4 Bundle (type collection) of one wound-size-panel Observation per visit, with the same
codes as ``woundscan analyze``. The wound identifier, when given, is the clinician's opaque key.
"""

from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from woundscan.analysis.bundle_io import load_bundle
from woundscan.analysis.compare import check_wound_id
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.measure import MeasureParams

FORMAT = "woundscan-series"
FORMAT_VERSION = 1
PLOTTED = (("area_mm2", "Area (mm²)"), ("volume_mm3", "Volume (mm³)"), ("max_depth_mm", "Max depth (mm)"))


@dataclass
class SeriesVisit:
    bundle: Path
    scan_id: str
    time: str | None
    format_version: int
    doc: dict[str, Any]  # a woundscan-analysis document


def _visit(path: Path, prm: MeasureParams) -> SeriesVisit:
    from woundscan.analysis.measure import measure
    from woundscan.analysis.run import FORMAT as AFORMAT
    from woundscan.analysis.run import measurement_document

    data = load_bundle(path)
    doc = None
    mj = path / "analysis" / "measurements.json"
    if mj.is_file():
        try:
            d = json.loads(mj.read_text(encoding="utf-8"))
            if d.get("format") == AFORMAT and d.get("bundle", {}).get("scan_id") == data.scan_id:
                doc = d
        except (OSError, ValueError):
            doc = None
    if doc is None:
        doc = measurement_document(data, measure(data, prm), prm)
    t = data.manifest.get("end_time_utc") or data.manifest.get("start_time_utc")
    return SeriesVisit(path, data.scan_id, t, data.format_version, doc)


def _plot(visits: list[SeriesVisit]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x = [datetime.fromisoformat(str(v.time).replace("Z", "+00:00")) if v.time else None for v in visits]
    if any(t is None for t in x):
        xs: list[Any] = list(range(1, len(visits) + 1))
    else:
        xs = x
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), dpi=100)
    for ax, (k, title) in zip(axes.ravel(), PLOTTED):
        val = [v.doc["measurements"].get(k, {}).get("value") for v in visits]
        unc = [v.doc["measurements"].get(k, {}).get("uncertainty") or 0.0 for v in visits]
        ax.errorbar(xs, [np.nan if a is None else a for a in val], yerr=unc, fmt="o-", capsize=4)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.tick_params(axis="x", labelrotation=30)
    ax = axes.ravel()[3]
    names = ("granulation", "fibrin", "necrosis", "skin", "unknown")
    colours = {"granulation": "#c0392b", "fibrin": "#e1c542", "necrosis": "#2d2d2d", "skin": "#e0b89a",
               "unknown": "#bbbbbb"}
    bottom = np.zeros(len(visits))
    pos = np.arange(len(visits))
    for nm in names:
        s = np.array([100.0 * v.doc.get("tissue_area_fraction", {}).get(nm, 0.0) for v in visits])
        ax.bar(pos, s, bottom=bottom, color=colours[nm], label=nm)
        bottom += s
    ax.set_xticks(pos, [str(t)[:10] if t else f"visit {i + 1}" for i, t in enumerate(v.time for v in visits)],
                  rotation=30)
    ax.set_title("Tissue (% of the bed)")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def fhir_bundle(visits: list[SeriesVisit], wound_id: str | None) -> dict[str, Any]:
    from woundscan.analysis.fhir import observation

    entries = []
    for v in visits:
        sw = v.doc.get("software", {}).get("woundscan") or ""
        obs = observation(v.doc, scan_id=v.scan_id, effective=v.time, flags=v.doc.get("flags", {}),
                          software=f"woundscan {sw}".strip())
        if wound_id:
            obs["identifier"].append({"system": "urn:woundscan:wound-id", "value": wound_id})
        entries.append({"fullUrl": f"urn:woundscan:scan:{v.scan_id}", "resource": obs})
    b: dict[str, Any] = {"resourceType": "Bundle", "type": "collection",
                         "timestamp": datetime.now(timezone.utc).isoformat(timespec="seconds"), "entry": entries}
    if wound_id:
        b["identifier"] = {"system": "urn:woundscan:wound-id", "value": wound_id}
    return b


def series(bundles: list[str | Path], *, wound_id: str | None = None, params: MeasureParams | None = None
           ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The series document and its files (``series.json``, ``series.png``, ``series.html``, ``fhir_bundle.json``)."""
    wound_id = check_wound_id(wound_id)
    paths = [Path(b) for b in bundles]
    if len(paths) < 2:
        raise AnalysisError("a series needs at least two bundles of the wound (one visit is `woundscan analyze`)")
    if len({p.resolve() for p in paths}) != len(paths):
        raise AnalysisError("the same bundle is given twice")
    prm = params or MeasureParams()
    visits = [_visit(p, prm) for p in paths]
    versions = {v.format_version for v in visits}
    if len(versions) > 1:
        raise AnalysisError("bundles of different format versions (" + ", ".join(
            f"{v.bundle}: {v.format_version}" for v in visits) + "): a series needs one format version")
    visits.sort(key=lambda v: (v.time or "", v.scan_id))
    png = _plot(visits)
    rows = []
    for v in visits:
        m = v.doc["measurements"]

        def cell(k: str) -> str:
            x = m.get(k) or {}
            if x.get("value") is None:
                return "<td>—</td>"
            return f"<td class=num>{x['value']:.1f} ± {(x.get('uncertainty') or 0):.1f}</td>"
        rows.append(f"<tr><td>{html.escape(str(v.time))}</td><td>{html.escape(v.scan_id)}</td>"
                    + "".join(cell(k) for k, _ in PLOTTED) + "</tr>")
    a0 = visits[0].doc["measurements"]["area_mm2"]["value"]
    a1 = visits[-1].doc["measurements"]["area_mm2"]["value"]
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "wound_id": wound_id,
           "visits": [{"scan_id": v.scan_id, "time": v.time, "measurements": v.doc["measurements"],
                       "tissue_area_fraction": v.doc.get("tissue_area_fraction", {}),
                       "flags": v.doc.get("flags", {})} for v in visits],
           "area_reduction_pct": 100.0 * (a0 - a1) / a0 if a0 else None,
           "files": {"report": "series.html", "picture": "series.png", "fhir": "fhir_bundle.json"}}
    page = ("<!doctype html><html><head><meta charset=utf-8><title>woundscan series</title><style>body{font-family:"
            "sans-serif;max-width:70em;margin:2em auto}td,th{padding:2px 8px}.num{text-align:right}</style></head>"
            f"<body><h1>Wound series</h1><p>wound {html.escape(wound_id or '(no identifier given)')}, "
            f"{len(visits)} visits; area reduction first → last: {doc['area_reduction_pct']:.1f} %</p>"
            "<table><tr><th>time</th><th>scan</th>" + "".join(f"<th>{html.escape(t)}</th>" for _, t in PLOTTED)
            + "</tr>" + "".join(rows) + "</table>"
            f"<img alt='measurements over time' src='data:image/png;base64,{base64.b64encode(png).decode()}'>"
            "<p>Error bars: 1 sigma of each measurement.</p></body></html>")
    files = {"series.json": json.dumps(doc, indent=1, allow_nan=False).encode(), "series.png": png,
             "series.html": page.encode(), "fhir_bundle.json": json.dumps(fhir_bundle(visits, wound_id),
                                                                          indent=1).encode()}
    return doc, files


def write_series(files: dict[str, bytes], out_dir: str | Path) -> Path:
    from woundscan.analysis.run import write_dir

    write_dir(Path(out_dir), files)
    return Path(out_dir)
