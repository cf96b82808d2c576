"""At-a-glance scan report: ``report.html`` in the bundle, self-contained (images embedded as PNG).

Progress per view (on the simulated bench beside the true coverage), per-stage timings, view
thumbnails with the detection outline, and two renderings of the fused model (top and oblique).
Everything is read back from the bundle's own files, so the report shows what the analysis package
will get. No external resources are referenced: the file opens offline and leaks nothing when viewed.
"""

from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from woundscan.acquisition.recording.bundle import LABELS, load_manifest, write_private
from woundscan.analysis.report import fmt_number, page, words

log = logging.getLogger(__name__)

_BG = (255, 255, 255)


def _png_b64(img_bgr: NDArray[np.uint8]) -> str:
    ok, enc = cv2.imencode(".png", img_bgr)
    if not ok:
        raise ValueError(f"cannot encode report image {img_bgr.shape}")
    return base64.b64encode(enc.tobytes()).decode("ascii")


def bar_chart(values: list[float], labels: list[str], *, title: str, unit: str, size: tuple[int, int] = (640, 260),
              vmax: float | None = None, horizontal: bool = False) -> str:
    """A bar chart drawn with matplotlib (``Figure`` + Agg, no display); returns a base64 PNG."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] / 100, size[1] / 100), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    ax.set_title(title, fontsize=10)
    if not values:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    elif horizontal:
        y = np.arange(len(values))[::-1]
        bars = ax.barh(y, values, color="#1f77b4")
        ax.set_yticks(y, labels)
        ax.set_xlabel(unit)
        ax.bar_label(bars, labels=[fmt_number(v, sig=3) for v in values], padding=2, fontsize=8)
        ax.set_xlim(0, (vmax or max(values)) * 1.15)
    else:
        x = np.arange(len(values))
        bars = ax.bar(x, values, color="#1f77b4")
        ax.set_xticks(x, labels)
        ax.set_ylabel(unit)
        ax.bar_label(bars, labels=[fmt_number(v, sig=3) for v in values], padding=2, fontsize=8)
        ax.set_ylim(0, (vmax if vmax is not None else max(max(values), 1e-12)) * 1.12)
    ax.spines[["top", "right"]].set_visible(False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def render_points(points: NDArray, colors: NDArray | None, *, view_dir: NDArray, up: NDArray,
                  size: int = 420, point_size_m: float = 0.0015) -> NDArray[np.uint8]:
    """Orthographic z-buffered splat of a point cloud seen along ``view_dir`` (BGR image).

    Nearest points win: points are drawn far-to-near so later (nearer) writes overwrite. Each
    point covers ``point_size_m`` (a bit over the 1 mm voxel, so a fused surface looks closed).
    """
    img = np.full((size, size, 3), _BG, np.uint8)
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] == 0:
        return img
    d = np.asarray(view_dir, dtype=np.float64)
    d /= np.linalg.norm(d)
    x = np.cross(d, np.asarray(up, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(d, x)  # image down
    c = p - p.mean(axis=0)
    u, v, depth = c @ x, c @ y, c @ d
    extent = max(np.ptp(u), np.ptp(v), 1e-9) * 1.08
    splat_px = int(np.clip(np.ceil(point_size_m / (extent / size)), 1, 8))
    px = ((u - u.min() + (extent - np.ptp(u)) / 2) / extent * (size - 1)).astype(np.int64)
    py = ((v - v.min() + (extent - np.ptp(v)) / 2) / extent * (size - 1)).astype(np.int64)
    col = np.full((p.shape[0], 3), 90, np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8)
    order = np.argsort(-depth)  # far first
    px, py, col = px[order], py[order], col[order][:, ::-1]  # RGB → BGR
    for dy in range(splat_px):
        for dx in range(splat_px):
            img[np.clip(py + dy, 0, size - 1), np.clip(px + dx, 0, size - 1)] = col
    return img


def _read_cloud(path: Path) -> tuple[NDArray, NDArray | None, NDArray | None]:
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    names = v.dtype.names or ()
    cols = np.column_stack([v["red"], v["green"], v["blue"]]) if "red" in names else None
    labels = np.asarray(v["label"]) if "label" in names else None
    return pts, cols, labels


def _thumbnail(bundle: Path, view: dict[str, Any], width: int = 220) -> NDArray[np.uint8] | None:
    files = view.get("files", {})
    if "color" not in files:
        return None
    img = cv2.imread(str(bundle / files["color"]), cv2.IMREAD_COLOR)
    if img is None:
        return None
    scale = width / img.shape[1]
    thumb = cv2.resize(img, (width, max(int(round(img.shape[0] * scale)), 1)), interpolation=cv2.INTER_AREA)
    if "mask" in files:
        m = cv2.imread(str(bundle / files["mask"]), cv2.IMREAD_GRAYSCALE)
        if m is not None:
            m = cv2.resize(m, (thumb.shape[1], thumb.shape[0]), interpolation=cv2.INTER_NEAREST)
            contours, _ = cv2.findContours((m > 127).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(thumb, contours, -1, (0, 220, 0), 2)
    cv2.putText(thumb, f"view {view['index']}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2,
                cv2.LINE_AA)
    cv2.putText(thumb, f"view {view['index']}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return thumb


def _img_tag(img: NDArray[np.uint8] | str, alt: str) -> str:
    b64 = img if isinstance(img, str) else _png_b64(img)
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


#: the simulated bench's metrics (against the phantom's ground truth) → name in words, unit
SIM_METRICS: dict[str, tuple[str, str]] = {
    "coverage@0.5mm": ("True wound surface with a measured point within 0.5 mm", "%"),
    "coverage@1mm": ("True wound surface with a measured point within 1 mm", "%"),
    "coverage@2mm": ("True wound surface with a measured point within 2 mm", "%"),
    "accuracy_mean_mm": ("Distance of measured points to the true surface, mean", "mm"),
    "accuracy_rms_mm": ("Distance of measured points to the true surface, RMS", "mm"),
    "accuracy_p95_mm": ("Distance of measured points to the true surface, 95th percentile", "mm"),
    "accuracy_max_mm": ("Distance of measured points to the true surface, largest", "mm"),
    "accuracy_points": ("Measured points compared", ""),
    "wound_area_mm2": ("True wound surface area of the phantom (not a measurement)", "mm²"),
}
STAGE_NAMES = {"detect": "finding the wound", "plan": "planning views", "move": "moving the arm",
               "settle": "waiting for the arm to settle", "acquire": "3-D scanning", "register": "aligning views",
               "fuse": "fusing", "finalize": "writing the bundle"}
REASON_NAMES = {"completed": "completed", "no_hypotheses": "complete: no further view would add to the model",
                "none_reachable": "complete: no further view is reachable",
                "all_too_similar": "complete: further views would repeat those taken",
                "view_budget": "complete: view budget used", "time_budget": "complete: time budget used",
                "no_wound_detected": "no wound found", "aborted": "stopped by the operator",
                "safety_stop": "safety stop", "fault": "device fault"}


def _metric(k: str, v: Any) -> tuple[str, str]:
    name, unit = SIM_METRICS.get(k, (words(k), "s" if k.endswith("_s") else ""))
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return name, str(v)
    if k.endswith("_mm"):
        unit = unit or "mm"
    return name, fmt_number(float(v), unit, sig=3) if not isinstance(v, int) or unit else f"{v:,}".replace(",", " ")


def write_report(bundle_dir: str | Path, manifest: dict[str, Any] | None = None) -> Path:
    """Write ``report.html`` into the bundle (0600) and return its path."""
    bundle = Path(bundle_dir)
    m = manifest if manifest is not None else load_manifest(bundle)
    views: list[dict[str, Any]] = m.get("views", [])
    esc = html.escape
    parts: list[str] = []

    dur = (m["end_time"] - m["start_time"]) if m.get("end_time") and m.get("start_time") else None
    cloud_info = m.get("cloud") or {}
    reason = m.get("termination_reason")
    reason_key = str(reason).split(":")[0]
    reason_txt = (f"{esc(REASON_NAMES.get(reason_key, words(reason_key)))} <code>{esc(str(reason))}</code>"
                  if reason else "—")
    complete = m.get("complete")
    rows = [("Scan", esc(str(m.get("scan_id")))),
            ("Complete", "yes" if complete else ("no" if complete is not None else "—")),
            ("Ended because", reason_txt),
            ("Started (UTC)", esc(str(m.get("start_time_utc") or "—"))),
            ("Ended (UTC)", esc(str(m.get("end_time_utc") or "—"))),
            ("Duration", esc(fmt_number(dur, "s", sig=3)) if dur is not None else "—"),
            ("Views", str(len(views))),
            ("Fused points", esc(f"{cloud_info['n_points']:,}".replace(",", " ")) if cloud_info.get("n_points")
             is not None else "—"),
            ("Point spacing (voxel)", esc(fmt_number(cloud_info["voxel_size_m"] * 1000, "mm", sig=2))
             if cloud_info.get("voxel_size_m") else "—")]
    hold = (m.get("patient_hold") or {}).get("patient_hold_s")
    if hold is not None:
        rows.append(("Patient kept still for", esc(fmt_number(hold, "s", sig=3))))
    parts.append("<table>" + "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows) + "</table>")
    parts.append("<p>This report shows the scan's data. The wound's measurements (area, volume, depth) come from "
                 "<code>woundscan analyze</code>, in <code>analysis/analysis.html</code>.</p>")

    metrics = m.get("metrics") or {}
    if metrics:
        mrows = "".join(f"<tr><td>{esc(n)}</td><td class=num>{esc(t)}</td></tr>"
                        for n, t in (_metric(k, v) for k, v in metrics.items()))
        if "sim" in m:
            scene = esc(str((m["sim"] or {}).get("scene")))
            parts.append(f"<div class=sim><h2>Simulated bench only: scene {scene}</h2><p>A simulated scan, checked "
                         "against the phantom's true geometry. These figures test the scanner software; they are "
                         "not measurements of a patient.</p><table>" + mrows + "</table></div>")
        else:
            parts.append("<h2>Scan figures</h2><table>" + mrows + "</table>")

    cov = [v.get("coverage") for v in views]
    if views and all(c is not None for c in cov):
        chart = bar_chart([100.0 * c for c in cov], [str(v["index"]) for v in views],
                          title="Progress after each view (estimate, no ground truth)", unit="%", vmax=100.0)
        true_cov = metrics.get("coverage@1mm") if "sim" in m else None
        per_view_true = [(v.get("extra") or {}).get("true_coverage") for v in views] if "sim" in m else []
        text = (f"<p>Progress is the scanner's own estimate of how much of the wound's surface it has measured: "
                f"the share of the wound's predicted surface with a measured point within 1 mm, worked out "
                f"without any ground truth. It was {esc(fmt_number(cov[-1], '%'))} after the "
                f"last view.")
        if isinstance(true_cov, (int, float)):
            diff = 100.0 * (cov[-1] - true_cov)
            text += (f" Simulated bench: the true coverage (the phantom's wound surface with a fused point within "
                     f"1 mm) was {esc(fmt_number(true_cov, '%'))}; the estimate was "
                     f"{esc(fmt_number(abs(diff), 'points', sig=2))} {'above' if diff >= 0 else 'below'} it.")
        if per_view_true and all(isinstance(t, (int, float)) for t in per_view_true):
            text += (" True coverage after each view: "
                     + esc(", ".join(fmt_number(t, "%") for t in per_view_true)) + ".")
        parts.append("<h2>Progress</h2>" + _img_tag(chart, "progress per view") + text + "</p>")
    else:
        chart = bar_chart([float(v.get("n_points", 0)) for v in views], [str(v["index"]) for v in views],
                          title="Points per view (progress not reported)", unit="points")
        parts.append("<h2>Progress</h2>" + _img_tag(chart, "points per view"))

    timings = m.get("timings_s") or {}
    if timings:
        stages = sorted(timings, key=lambda k: -timings[k])
        names = [STAGE_NAMES.get(k, words(k)) for k in stages]
        parts.append("<h2>Time per stage</h2>" + _img_tag(
            bar_chart([timings[k] for k in stages], names, title="Wall time per stage", unit="s",
                      horizontal=True), "timings")
            + "<table>" + "".join(f"<tr><td>{esc(n)}</td><td class=num>{esc(fmt_number(timings[k], 's', sig=3))}"
                                  "</td></tr>" for n, k in zip(names, stages)) + "</table>")

    thumbs = [(v, _thumbnail(bundle, v)) for v in views]
    if any(t is not None for _, t in thumbs):
        parts.append("<h2>Views</h2><div class=grid>" + "".join(
            f"<figure>{_img_tag(t, 'view ' + str(v['index']))}<figcaption>view {v['index']}: "
            + esc(f"{v.get('n_points', 0):,}".replace(",", "\u2009")) + " points"
            + (f", progress {esc(fmt_number(v['coverage'], '%'))}" if v.get("coverage") is not None
               else "")
            + "</figcaption></figure>" for v, t in thumbs if t is not None) + "</div>")

    if cloud_info.get("file") and (bundle / cloud_info["file"]).exists():
        pts, cols, labels = _read_cloud(bundle / cloud_info["file"])
        renders = [render_points(pts, cols, view_dir=np.array([0.0, 0.0, -1.0]), up=np.array([1.0, 0.0, 0.0])),
                   render_points(pts, cols, view_dir=np.array([-1.0, 0.0, -1.0]), up=np.array([0.0, 0.0, 1.0]))]
        label_txt = ""
        if labels is not None and labels.size:
            counts = {LABELS.get(int(k), str(k)): int(n) for k, n in zip(*np.unique(labels, return_counts=True))}
            label_txt = "<p>Points per label: " + esc(", ".join(
                f"{k} {n:,}".replace(",", "\u2009") for k, n in counts.items())) + "</p>"
        parts.append("<h2>Fused 3-D model (from above, and oblique)</h2>"
                     + "".join(_img_tag(r, "fused model") for r in renders) + label_txt)

    doc = page(f"woundscan scan report {m.get('scan_id')}",
               f"<h1>Scan report — {esc(str(m.get('scan_id')))}</h1>" + "".join(parts), css="figure{margin:0}")
    out = bundle / "report.html"
    write_private(out, doc)
    return out
