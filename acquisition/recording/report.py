"""At-a-glance scan report: ``report.html`` in the bundle, self-contained (images embedded as PNG).

Coverage per view, per-stage timings, view thumbnails with the detection outline, and two
renderings of the fused model (top and oblique). Everything is read back from the bundle's own
files, so the report shows what the analysis package will get. No external resources are
referenced: the file opens offline and leaks nothing when viewed.
"""

from __future__ import annotations

import base64
import html
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from woundscan.acquisition.recording.bundle import LABELS, _write_private, load_manifest

log = logging.getLogger(__name__)

_BG = (255, 255, 255)
_FG = (40, 40, 40)
_BAR = (180, 120, 30)  # BGR


def _png_b64(img_bgr: NDArray[np.uint8]) -> str:
    ok, enc = cv2.imencode(".png", img_bgr)
    if not ok:
        raise ValueError(f"cannot encode report image {img_bgr.shape}")
    return base64.b64encode(enc.tobytes()).decode("ascii")


def bar_chart(values: list[float], labels: list[str], *, title: str, unit: str, size: tuple[int, int] = (640, 260),
              vmax: float | None = None) -> NDArray[np.uint8]:
    """A simple vertical bar chart drawn with OpenCV (BGR image)."""
    w, h = size
    img = np.full((h, w, 3), _BG, np.uint8)
    cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, _FG, 1, cv2.LINE_AA)
    if not values:
        cv2.putText(img, "no data", (w // 2 - 40, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, _FG, 1, cv2.LINE_AA)
        return img
    left, right, top, bottom = 50, 10, 35, 40
    top_v = vmax if vmax is not None else max(max(values), 1e-12)
    cv2.line(img, (left, top), (left, h - bottom), _FG, 1)
    cv2.line(img, (left, h - bottom), (w - right, h - bottom), _FG, 1)
    cv2.putText(img, f"{top_v:.3g} {unit}", (2, top + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _FG, 1, cv2.LINE_AA)
    slot = (w - left - right) / len(values)
    for i, (v, lab) in enumerate(zip(values, labels)):
        x0 = int(left + i * slot + 0.15 * slot)
        x1 = int(left + (i + 1) * slot - 0.15 * slot)
        y = int((h - bottom) - (h - bottom - top) * min(max(v / top_v, 0.0), 1.0))
        cv2.rectangle(img, (x0, y), (max(x1, x0 + 1), h - bottom), _BAR, -1)
        cv2.putText(img, f"{v:.3g}", (x0, max(y - 4, top)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _FG, 1, cv2.LINE_AA)
        cv2.putText(img, lab[:10], (x0, h - bottom + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _FG, 1, cv2.LINE_AA)
    return img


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


def _img_tag(img: NDArray[np.uint8], alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{_png_b64(img)}">'


def write_report(bundle_dir: str | Path, manifest: dict[str, Any] | None = None) -> Path:
    """Write ``report.html`` into the bundle (0600) and return its path."""
    bundle = Path(bundle_dir)
    m = manifest if manifest is not None else load_manifest(bundle)
    views: list[dict[str, Any]] = m.get("views", [])
    esc = html.escape
    parts: list[str] = []

    dur = (m["end_time"] - m["start_time"]) if m.get("end_time") and m.get("start_time") else None
    cloud_info = m.get("cloud") or {}
    rows = [("scan id", m.get("scan_id")), ("complete", m.get("complete")),
            ("termination reason", m.get("termination_reason")), ("start (UTC)", m.get("start_time_utc")),
            ("end (UTC)", m.get("end_time_utc")), ("duration", f"{dur:.1f} s" if dur is not None else None),
            ("views", len(views)), ("fused points", cloud_info.get("n_points")),
            ("voxel", f"{cloud_info['voxel_size_m'] * 1000:.2g} mm" if cloud_info.get("voxel_size_m") else None)]
    if "sim" in m:
        rows.append(("simulated scene", (m["sim"] or {}).get("scene")))
    for k, v in (m.get("metrics") or {}).items():
        rows.append((k, v))
    parts.append("<table>" + "".join(f"<tr><th>{esc(str(k))}</th><td>{esc(str(v))}</td></tr>" for k, v in rows)
                 + "</table>")

    cov = [v.get("coverage") for v in views]
    if views and all(c is not None for c in cov):
        chart = bar_chart([100.0 * c for c in cov], [str(v["index"]) for v in views],
                          title="coverage after each view", unit="%", vmax=100.0)
    else:
        chart = bar_chart([float(v.get("n_points", 0)) for v in views], [str(v["index"]) for v in views],
                          title="points per view (coverage not reported)", unit="pts")
    parts.append("<h2>Coverage</h2>" + _img_tag(chart, "coverage per view"))

    timings = m.get("timings_s") or {}
    if timings:
        stages = sorted(timings, key=lambda k: -timings[k])
        parts.append("<h2>Timings</h2>" + _img_tag(
            bar_chart([timings[k] for k in stages], stages, title="wall time per stage", unit="s"), "timings")
            + "<table>" + "".join(f"<tr><th>{esc(k)}</th><td>{timings[k]:.3f} s</td></tr>" for k in stages)
            + "</table>")

    thumbs = [(v, _thumbnail(bundle, v)) for v in views]
    if any(t is not None for _, t in thumbs):
        parts.append("<h2>Views</h2><div class=grid>" + "".join(
            f"<figure>{_img_tag(t, 'view ' + str(v['index']))}<figcaption>{v.get('n_points', 0)} pts"
            + (f", coverage {100 * v['coverage']:.1f} %" if v.get("coverage") is not None else "")
            + "</figcaption></figure>" for v, t in thumbs if t is not None) + "</div>")

    if cloud_info.get("file") and (bundle / cloud_info["file"]).exists():
        pts, cols, labels = _read_cloud(bundle / cloud_info["file"])
        renders = [render_points(pts, cols, view_dir=np.array([0.0, 0.0, -1.0]), up=np.array([1.0, 0.0, 0.0])),
                   render_points(pts, cols, view_dir=np.array([-1.0, 0.0, -1.0]), up=np.array([0.0, 0.0, 1.0]))]
        label_txt = ""
        if labels is not None and labels.size:
            counts = {LABELS.get(int(k), str(k)): int(n) for k, n in zip(*np.unique(labels, return_counts=True))}
            label_txt = "<p>points per label: " + esc(", ".join(f"{k} {n}" for k, n in counts.items())) + "</p>"
        parts.append("<h2>Fused model</h2>" + "".join(_img_tag(r, "fused model") for r in renders) + label_txt)

    doc = ("<!doctype html><html><head><meta charset=utf-8><title>woundscan scan report</title><style>"
           "body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;margin:.5em 0}"
           "th,td{border:1px solid #ccc;padding:3px 8px;text-align:left}.grid{display:flex;flex-wrap:wrap;gap:8px}"
           "figure{margin:0}img{max-width:100%}</style></head><body>"
           f"<h1>Scan {esc(str(m.get('scan_id')))}</h1>" + "".join(parts) + "</body></html>")
    out = bundle / "report.html"
    _write_private(out, doc.encode("utf-8"))
    return out
