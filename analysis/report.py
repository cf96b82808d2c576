"""``analysis.html``: depth map with the rim, tissue map, cross-section through the deepest point
and the values table; pictures by matplotlib (``Figure`` + Agg, no display, no pyplot state)."""

from __future__ import annotations

import base64
import html
import io
import math
from typing import Any

import numpy as np

from woundscan.analysis.measure import Result

TISSUE_COLORS = {-1: "#bdbdbd", 0: "#e8c4a8", 1: "#c0392b", 2: "#f1c40f", 3: "#2c2c2c"}

# --- numbers and names a clinician reads (also used by the scan's report.html) -------------------

#: measurement key → (name in words, unit as printed)
VALUE_NAMES: dict[str, tuple[str, str]] = {
    "perimeter_mm": ("Perimeter (length of the wound edge)", "mm"),
    "area_mm2": ("Area (virtual skin over the wound)", "mm²"),
    "wound_surface_area_mm2": ("Wound bed surface area", "mm²"),
    "projected_area_mm2": ("Projected area (seen from above)", "mm²"),
    "volume_mm3": ("Volume", "mm³"),
    "volume_grid_mm3": ("Volume, cross-check (grid integration)", "mm³"),
    "max_depth_mm": ("Maximum depth", "mm"),
    "mean_depth_mm": ("Mean depth", "mm"),
    "length_mm": ("Length", "mm"),
    "width_mm": ("Width", "mm"),
    "lid_fit_rms_mm": ("Virtual skin fit to the surrounding skin (RMS)", "mm"),
    "bed_measured_fraction": ("Share of the wound bed measured", "%"),
    "bed_colour_fraction": ("Share of the wound bed seen in colour", "%"),
}

FLAG_NAMES: dict[str, str] = {
    "bed_coverage_low": "Too little of the wound bed was measured",
    "lid_residual_high": "The surrounding skin is not smooth (virtual skin fits poorly)",
    "skin_ring_incomplete": "Surrounding skin not seen all the way round",
    "undermining_suspected": "Undermining suspected (pocket under the skin is not measured)",
    "boundary_open": "Wound edge runs out of the scanned area",
    "several_wound_regions": "Several separate wound regions (the largest is measured)",
    "volume_methods_disagree": "The two volume computations disagree",
    "legacy_bundle": "Old bundle format (wound edge from the inflated detection mask)",
    "wound_labelled_as_skin": "Part of the wound was labelled as skin (wound edge may lie inside the wound)",
}


def _decimals_for(step: float) -> int:
    """Decimals that show ``step`` to two significant digits (25 → 0, 0.31 → 2)."""
    if not math.isfinite(step) or step <= 0:
        return 1
    return max(0, 1 - int(math.floor(math.log10(step))))


def fmt_number(value: float | None, unit: str = "", *, sig: int = 3, uncertainty: float | None = None) -> str:
    """A value as a person reads it: ``2302 mm² ± 25``, ``36.9 %`` (fractions given with unit ``%``),
    ``12.2 mm``; precision from the uncertainty when there is one, else ``sig`` significant digits
    (never more decimals than a fraction of a unit needs, and no exponent)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    v = float(value)
    u = None if uncertainty is None else float(uncertainty)
    if unit == "%":
        v, u = 100.0 * v, None if u is None else 100.0 * u
    if u is not None and math.isfinite(u) and u > 0:
        d = _decimals_for(u)
    elif unit == "%":
        d = 1
    else:
        mag = int(math.floor(math.log10(abs(v)))) if v != 0 else 0
        d = max(0, sig - 1 - mag)
    d = min(d, 3)
    text = f"{v:,.{d}f}".replace(",", " ")  # thin space between thousands
    sep = " " if unit else ""
    out = f"{text}{sep}{unit}" if unit else text
    if u is not None and math.isfinite(u) and u > 0:
        ut = f"{u:,.{d}f}".replace(",", " ")
        out += f" ± {ut}"
    return out


def words(key: str) -> str:
    """``coverage_estimate`` → ``Coverage estimate`` (for keys without a name of their own)."""
    t = key.replace("@", " at ").replace("_", " ").strip()
    return t[:1].upper() + t[1:]


def page(title: str, body: str, *, css: str = "") -> bytes:
    """A self-contained HTML page; an inline script marks the page when every picture decoded
    (``<p id="render-check" data-ok="yes">``): the browser test reads it back."""
    check = ("<p id=render-check data-ok=no hidden></p><script>"
             "addEventListener('load',function(){var im=[].slice.call(document.images),"
             "bad=im.filter(function(i){return !(i.complete&&i.naturalWidth>0)});"
             "var p=document.getElementById('render-check');p.dataset.images=im.length;p.dataset.broken=bad.length;"
             "p.dataset.ok=bad.length?'no':'yes'});</script>")
    doc = (f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{html.escape(title)}</title><style>"
           "body{font-family:sans-serif;margin:1.5em;color:#222;max-width:1250px}"
           "table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #ccc;padding:3px 8px;text-align:left}"
           "td.num{text-align:right;font-variant-numeric:tabular-nums}figure{display:inline-block;margin:.5em}"
           "img{max-width:100%}.sim{background:#f3f0ff;border-left:4px solid #7b61c4;padding:.3em .8em;margin:1em 0}"
           ".grid{display:flex;flex-wrap:wrap;gap:8px}li.on{color:#b00;font-weight:bold}li.off{color:#666}"
           "code{color:#666;font-size:85%}" + css + "</style></head><body>" + body + check + "</body></html>")
    return doc.encode("utf-8")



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
    esc = html.escape
    meas = doc["measurements"]
    rows = []
    for k, m in meas.items():
        name, unit = VALUE_NAMES.get(k, (words(k), ""))
        rows.append(f"<tr><td>{esc(name)}</td><td class=num>{esc(fmt_number(m.get('value'), unit, uncertainty=m.get('uncertainty')))}"
                    "</td></tr>")
    tissue = "".join(f"<tr><td>{esc(k.capitalize())}</td><td class=num>{esc(fmt_number(v, '%'))}</td></tr>"
                     for k, v in doc["tissue_area_fraction"].items())
    raised = [k for k, v in doc["flags"].items() if v]
    flags = ("".join(f"<li class=on>{esc(FLAG_NAMES.get(k, words(k)))}</li>" for k in raised)
             if raised else "<li class=off>none raised</li>")
    notes = "".join(f"<li>{esc(n)}</li>" for n in doc["notes"])
    cmp_rows = ""
    if doc.get("sim_comparison"):
        def err(c: dict[str, Any]) -> str:
            return "—" if c["error_pct"] is None else f"{c['error_pct']:+.1f} %"

        cmp_rows = ("<div class=sim><h2>Simulated bench only: against the phantom's ground truth</h2>"
                    "<p>These figures exist only for a simulated scan; they are for checking the software, not "
                    "measurements of a patient.</p><table><tr><th>value</th><th>phantom's truth</th><th>measured</th>"
                    "<th>error</th></tr>"
                    + "".join(f"<tr><td>{esc(VALUE_NAMES.get(k, (words(k), ''))[0])}</td>"
                              f"<td class=num>{esc(fmt_number(c['truth'], VALUE_NAMES.get(k, ('', ''))[1]))}</td>"
                              f"<td class=num>{esc(fmt_number(c['measured'], VALUE_NAMES.get(k, ('', ''))[1]))}</td>"
                              f"<td class=num>{err(c)}</td></tr>" for k, c in doc["sim_comparison"].items())
                    + "</table></div>")
    pics = [("Depth below the virtual skin, wound edge in white", depth_map(r)), ("Tissue", tissue_map(r)),
            ("Cross-section through the deepest point", cross_section(r))]
    imgs = "".join(f"<figure><img alt='{esc(t)}' src='data:image/png;base64,{b}'>"
                   f"<figcaption>{esc(t)}</figcaption></figure>" for t, b in pics)
    sid = esc(str(doc["bundle"]["scan_id"]))

    def v(k: str) -> str:
        m = meas.get(k) or {}
        name, unit = VALUE_NAMES.get(k, (words(k), ""))
        return esc(fmt_number(m.get("value"), unit, uncertainty=m.get("uncertainty")))

    headline = (f"<p class=headline><b>Area {v('area_mm2')}</b> · perimeter {v('perimeter_mm')} · "
                f"<b>volume {v('volume_mm3')}</b> · maximum depth {v('max_depth_mm')} · "
                f"length {v('length_mm')} × width {v('width_mm')}</p>")
    body = (f"<h1>Wound measurement — scan {sid}</h1>{headline}"
            + ("<h2>Please check</h2><ul>" + flags + "</ul>" if raised else "")
            + f"{imgs}<h2>Values</h2><p>± is one standard uncertainty.</p><table><tr><th>value</th><th>measured</th>"
            f"</tr>{''.join(rows)}</table><h2>Tissue by area</h2><table>{tissue}</table>"
            + ("" if raised else f"<h2>Quality flags</h2><ul>{flags}</ul>")
            + (f"<h2>Notes</h2><ul>{notes}</ul>" if notes else "")
            + f"{cmp_rows}<h2>Method</h2><p>{esc(doc['method']['summary'])}</p>")
    return page(f"woundscan wound measurement {doc['bundle']['scan_id']}", body,
                css=".headline{font-size:120%}")
