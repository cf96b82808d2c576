"""``analysis.html``: depth map with the rim, tissue map, cross-section through the deepest point
and the values table; pictures by matplotlib (``Figure`` + Agg, no display, no pyplot state)."""

from __future__ import annotations

import base64
import html
import io
from typing import Any

import numpy as np

from woundscan.analysis.measure import Result

TISSUE_COLORS = {-1: "#bdbdbd", 0: "#e8c4a8", 1: "#c0392b", 2: "#f1c40f", 3: "#2c2c2c"}


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode()


def _figure(w: float = 5.2, h: float = 4.2):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h))


def depth_map(r: Result) -> str:
    fig = _figure()
    ax = fig.add_subplot()
    g = r.depth_grid
    im = ax.imshow(g["depth"], origin="lower", extent=(g["u"][0], g["u"][-1], g["v"][0], g["v"][-1]),
                   cmap="viridis", interpolation="nearest")
    rim = np.vstack([r.rim, r.rim[:1]])
    ax.plot(rim[:, 0], rim[:, 1], "w-", lw=1.5, label="rim")
    ax.plot(*r.deepest_local[:2], "r+", ms=12, mew=2, label="deepest")
    ax.set_xlabel("u (mm, along the length)")
    ax.set_ylabel("v (mm)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=ax, label="depth below the virtual skin (mm)")
    return _png(fig)


def tissue_map(r: Result) -> str:
    from matplotlib.colors import ListedColormap

    fig = _figure()
    ax = fig.add_subplot()
    keys = sorted(TISSUE_COLORS)
    cmap = ListedColormap([TISSUE_COLORS[k] for k in keys])
    v = r.bed.vertices
    ax.tripcolor(v[:, 0], v[:, 1], r.bed.triangles, facecolors=r.bed_tissue.astype(float) + 1, cmap=cmap,
                 vmin=-0.5, vmax=len(keys) - 0.5)
    rim = np.vstack([r.rim, r.rim[:1]])
    ax.plot(rim[:, 0], rim[:, 1], "k-", lw=1)
    from matplotlib.patches import Patch

    names = {-1: "unknown", 0: "skin", 1: "granulation", 2: "fibrin", 3: "necrosis"}
    ax.legend(handles=[Patch(color=TISSUE_COLORS[k], label=names[k]) for k in keys], fontsize=8, loc="upper right")
    ax.set_aspect("equal")
    ax.set_xlabel("u (mm)")
    ax.set_ylabel("v (mm)")
    return _png(fig)


def cross_section(r: Result) -> str:
    from scipy.interpolate import LinearNDInterpolator

    fig = _figure(6.5, 3.0)
    ax = fig.add_subplot()
    d = np.asarray(r.diagnostics.get("length_axis_local", [1.0, 0.0]))
    c = r.deepest_local[:2]
    proj = (r.rim[:, :2] - c) @ d
    t = np.linspace(proj.min() - 8, proj.max() + 8, 600)
    line = c[None, :] + t[:, None] * d[None, :]
    bed = LinearNDInterpolator(r.bed.vertices[:, :2], r.bed.vertices[:, 2])(line)
    lid = LinearNDInterpolator(r.lid.vertices[:, :2], r.lid.vertices[:, 2])(line)
    ax.plot(t, lid, "--", color="#1f77b4", label="virtual skin (lid)")
    ax.plot(t, bed, "-", color="#c0392b", label="wound bed")
    ax.fill_between(t, bed, lid, where=np.isfinite(bed) & np.isfinite(lid), color="#c0392b", alpha=0.15)
    ax.set_xlabel("along the length through the deepest point (mm)")
    ax.set_ylabel("height (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    return _png(fig)


def write_html(doc: dict[str, Any], r: Result) -> bytes:
    rows = []
    for k, m in doc["measurements"].items():
        u = m.get("uncertainty")
        val = m.get("value")
        rows.append(f"<tr><td>{html.escape(k)}</td><td>{'' if val is None else f'{val:.2f}'}</td>"
                    f"<td>{'' if u is None else f'± {u:.2f}'}</td></tr>")
    tissue = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.1%}</td></tr>"
                     for k, v in doc["tissue_area_fraction"].items())
    flags = "".join(f"<li class='{'on' if v else 'off'}'>{html.escape(k)}: {'yes' if v else 'no'}</li>"
                    for k, v in doc["flags"].items())
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in doc["notes"])
    cmp_rows = ""
    if doc.get("sim_comparison"):
        def err(c: dict[str, Any]) -> str:
            return "" if c["error_pct"] is None else f"{c['error_pct']:+.2f} %"

        cmp_rows = ("<h2>Against the simulated bench's ground truth (reporting only)</h2><table><tr><th>value</th>"
                    "<th>truth</th><th>measured</th><th>error</th></tr>"
                    + "".join(f"<tr><td>{html.escape(k)}</td><td>{c['truth']:.2f}</td><td>{c['measured']:.2f}</td>"
                              f"<td>{err(c)}</td></tr>" for k, c in doc["sim_comparison"].items()) + "</table>")
    pics = [("Depth below the virtual skin", depth_map(r)), ("Tissue", tissue_map(r)),
            ("Cross-section through the deepest point", cross_section(r))]
    imgs = "".join(f"<figure><img alt='{html.escape(t)}' src='data:image/png;base64,{b}'>"
                   f"<figcaption>{html.escape(t)}</figcaption></figure>" for t, b in pics)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>woundscan analysis {html.escape(doc['bundle']['scan_id'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}}table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 8px;text-align:right}}td:first-child{{text-align:left}}
figure{{display:inline-block;margin:.5em}}li.on{{color:#b00;font-weight:bold}}li.off{{color:#666}}</style></head><body>
<h1>Wound analysis — scan {html.escape(doc['bundle']['scan_id'])}</h1>
<p>{html.escape(doc['method']['summary'])}</p>
{imgs}
<h2>Values</h2><table><tr><th>value</th><th>measured</th><th>uncertainty (1σ)</th></tr>{''.join(rows)}</table>
<h2>Tissue by area</h2><table>{tissue}</table>
<h2>Quality flags</h2><ul>{flags}</ul><ul>{notes}</ul>
{cmp_rows}
</body></html>"""
    return page.encode("utf-8")
