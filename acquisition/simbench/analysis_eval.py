"""``woundscan analyze-eval`` (issue 17.7): the offline analysis against the phantoms' ground truth.

Two tiers, so measurement error and scanning error are seen apart:

* **synthetic** — bundles made straight from the phantom mesh, no robot and no scanner: orthographic
  ray casts along the wound normal and four 30°-tilted directions (what such views see, occlusion
  included), fused into 1 mm voxels, labelled from the mesh's triangle labels. Variants: ``exact``
  labels; ``inflated+noisy`` (the wound label grown by ``inflate_mm`` as a detector's mask would be,
  points moved by Gaussian noise of ``noise_mm`` along their normal, and labels flipped at random
  within 2 mm of the true boundary with probability ``flip``).
* **end-to-end** — ``woundscan scan --sim --scene NAME --seed N`` (the default scan, in a child
  process), then ``woundscan.analysis.run.analyze`` on its bundle.

Errors are signed percentages against ``sim.ground_truth`` (perimeter, area = the lid area, volume)
and millimetres for the maximum depth; beside them seed 000's published errors for that phantom
(seed 000 section 5.1; the Vinnie ulcers have no published ground truth).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

#: seed 000 section 5.1: |error| % against Seymour II's ground truth (P, A, V); None = not published
SEED000_ERRORS_PCT: dict[str, tuple[float | None, float | None, float | None]] = {
    "seymour-stage3": (2.62, 2.86, 4.59),
    "seymour-dehisced": (0.89, 6.23, 5.95),
    "seymour-stage4": (4.96, 8.02, 8.94),
    "vinnie-neuropathic": (None, None, None),
    "vinnie-venous-large": (None, None, None),
    "vinnie-venous-small": (None, None, None),
}
KEYS = ("perimeter_mm", "area_mm2", "volume_mm3")


@dataclass
class Row:
    tier: str  # "synthetic exact", "synthetic inflated+noisy", "end-to-end"
    phantom: str
    seed: int
    errors_pct: dict[str, float | None] = field(default_factory=dict)  # signed, per KEYS
    depth_error_mm: float | None = None
    measured: dict[str, float | None] = field(default_factory=dict)
    truth: dict[str, float | None] = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)
    analysis_s: float = 0.0
    error: str = ""
    bundle: str = ""


def phantom_names() -> list[str]:
    """The built-in phantoms (``woundscan sim phantoms``)."""
    from woundscan.mocks.phantoms import phantom_names as names

    return names()


def phantom_views_cloud(name: str, *, seed: int = 0, spacing_mm: float = 0.25, tilt_deg: float = 30.0):
    """The phantom as five orthographic ray-cast views fuse it: points (mm, base), normals, labels, truth."""
    from woundscan.mocks import phantoms
    from woundscan.mocks.phantoms.visits import raycast_views, scene_triangles, voxel_fuse

    scene = phantoms.build_phantom(name, seed)
    gt = scene.ground_truth
    c = np.asarray(gt["wound_center_base"]) * 1e3
    radius = np.linalg.norm(np.asarray(gt["rim_base"]) * 1e3 - c, axis=1).max() + 30.0
    p, nrm, lab, _ = raycast_views(*scene_triangles(scene), center_mm=c, normal=gt["wound_normal_base"],
                                   radius_mm=radius, spacing_mm=spacing_mm, tilt_deg=tilt_deg,
                                   target_id=int(gt.get("target_wound_id", 1)))
    P, N, T, _ = voxel_fuse(p, nrm, lab >= 1, lab, 1.0, np.random.default_rng(seed))
    return P, N, T, {k: v for k, v in gt.items() if k != "rim_base"}


def spoil_labels(P: NDArray, N: NDArray, T: NDArray, *, inflate_mm: float, noise_mm: float, flip: float,
                 seed: int) -> tuple[NDArray, NDArray]:
    """(points, wound label) as a detector and a scanner would spoil them; tissue stays the truth's."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed + 1000)
    W = T >= 1
    tree = cKDTree(P[W])
    d_in, _ = tree.query(P, distance_upper_bound=inflate_mm + 2.5)
    d_out, _ = cKDTree(P[~W]).query(P, distance_upper_bound=2.5)
    label = (W | (d_in <= inflate_mm)).astype(np.int32)
    band = (np.minimum(d_in, d_out) <= 2.0)
    flips = band & (rng.random(len(P)) < flip)
    label = np.where(flips, 1 - label, label)
    P2 = P + N * rng.normal(0.0, noise_mm, (len(P), 1))
    return P2, label


def write_synthetic_bundle(out: Path, name: str, P_mm: NDArray, N: NDArray, label: NDArray, tissue: NDArray,
                           truth: dict[str, Any]) -> Path:
    from plyfile import PlyData, PlyElement

    out.mkdir(parents=True, exist_ok=True)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "<i4"), ("label_tight", "<i4"),
              ("tissue", "<i4"), ("n_views", "<i4")]
    arr = np.empty(len(P_mm), dtype=fields)
    P = P_mm * 1e-3
    arr["x"], arr["y"], arr["z"] = P.T
    arr["nx"], arr["ny"], arr["nz"] = N.T
    col = np.where((label >= 1)[:, None], [180, 40, 40], [220, 180, 160]).astype(np.uint8)
    arr["red"], arr["green"], arr["blue"] = col.T
    arr["label"] = label
    arr["label_tight"] = label
    arr["tissue"] = np.where(label >= 1, np.maximum(tissue, 1), 0)
    arr["n_views"] = 5
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(out / "cloud.ply"))
    manifest = {"format": "woundscan-bundle", "format_version": 2, "scan_id": f"synthetic-{name}",
                "complete": True, "end_time_utc": "2026-12-25T00:00:00.000Z",
                "cloud": {"file": "cloud.ply", "frame": "base", "voxel_size_m": 0.001, "n_points": len(P)},
                "views": [], "sim": {"scene": name, "ground_truth": truth, "synthetic": "ray-cast views of the mesh"}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out


def _row_from(tier: str, phantom: str, seed: int, bundle: Path, t0: float) -> Row:
    from woundscan.analysis.run import analyze
    from woundscan.core.errors import WoundscanError

    truth = (json.loads((bundle / "manifest.json").read_text()).get("sim") or {}).get("ground_truth") or {}
    row = Row(tier, phantom, seed, bundle=str(bundle))
    try:
        doc = analyze(bundle).document
    except WoundscanError as e:
        row.error = str(e)
        return row
    row.analysis_s = time.perf_counter() - t0
    meas = doc["measurements"]
    for k in (*KEYS, "max_depth_mm"):
        v = (meas.get(k) or {}).get("value")
        tv = truth.get(k)
        row.measured[k], row.truth[k] = v, tv
        if k in KEYS:
            row.errors_pct[k] = (None if v is None or not tv or (k == "volume_mm3" and tv < 50.0)
                                 else 100.0 * (v - tv) / tv)
    if row.measured.get("max_depth_mm") is not None and row.truth.get("max_depth_mm") is not None:
        row.depth_error_mm = float(row.measured["max_depth_mm"]) - float(row.truth["max_depth_mm"])
    row.flags = sorted(k for k, on in doc["flags"].items() if on)
    return row


def synthetic_tier(phantoms: list[str], workdir: Path, *, seed: int = 0, inflate_mm: float = 1.5,
                   noise_mm: float = 0.3, flip: float = 0.05, log: Callable[[str], None] = print) -> list[Row]:
    rows = []
    for name in phantoms:
        P, N, T, truth = phantom_views_cloud(name, seed=seed)
        P2, lab2 = spoil_labels(P, N, T, inflate_mm=inflate_mm, noise_mm=noise_mm, flip=flip, seed=seed)
        for tier, pts, lab in (("synthetic exact", P, (T >= 1).astype(np.int32)),
                               ("synthetic inflated+noisy", P2, lab2)):
            t0 = time.perf_counter()
            b = write_synthetic_bundle(workdir / tier.replace(" ", "-").replace("+", "-") / name, name, pts, N, lab,
                                       T, truth)
            rows.append(_row_from(tier, name, seed, b, t0))
            log(f"{tier:<25} {name:<20} {_fmt_errs(rows[-1])}")
    return rows


def end_to_end_tier(phantoms: list[str], seeds: list[int], workdir: Path, *, extra_args: list[str] | None = None,
                    log: Callable[[str], None] = print) -> list[Row]:
    rows = []
    for name in phantoms:
        for seed in seeds:
            out = workdir / "end-to-end" / f"{name}-seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            before = {p.name for p in out.iterdir()}
            cmd = [sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--sim", "--scene", name, "--seed",
                   str(seed), "--out", str(out), "--quiet", *(extra_args or [])]
            t_scan = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True)
            new = sorted(p for p in out.iterdir() if p.is_dir() and p.name not in before)
            if not new or not (new[-1] / "cloud.ply").exists():
                why = ""
                if new:  # the bundle names the reason; stderr's last line may be a warning
                    try:
                        why = str(json.loads((new[-1] / "manifest.json").read_text()).get("termination_reason") or "")
                    except (OSError, ValueError):
                        why = ""
                tail = (r.stderr or r.stdout).strip().splitlines()[-1:]
                rows.append(Row("end-to-end", name, seed, error=f"scan failed (exit {r.returncode}): "
                                f"{why or (tail[0] if tail else '')}"))
                log(f"end-to-end {name} seed {seed}: {rows[-1].error}")
                continue
            log(f"end-to-end {name} seed {seed}: scanned in {time.perf_counter() - t_scan:.0f} s, analysing")
            rows.append(_row_from("end-to-end", name, seed, new[-1], time.perf_counter()))
            log(f"{'end-to-end':<25} {name:<20} {_fmt_errs(rows[-1])}")
    return rows


def _pct(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:+.2f}"


def _fmt_errs(r: Row) -> str:
    if r.error:
        return f"error: {r.error}"
    e = r.errors_pct
    d = "—" if r.depth_error_mm is None else f"{r.depth_error_mm:+.2f}"
    return f"P {_pct(e.get('perimeter_mm'))} %  A {_pct(e.get('area_mm2'))} %  V {_pct(e.get('volume_mm3'))} %  depth {d} mm"


def summarise(rows: list[Row]) -> list[dict[str, Any]]:
    """Per tier and phantom: mean |error| over seeds and the coefficient of variation of the measured values."""
    out = []
    for tier in dict.fromkeys(r.tier for r in rows):
        for name in dict.fromkeys(r.phantom for r in rows if r.tier == tier):
            rs = [r for r in rows if r.tier == tier and r.phantom == name and not r.error]
            ent: dict[str, Any] = {"tier": tier, "phantom": name, "runs": len(rs),
                                   "failed": sum(1 for r in rows if r.tier == tier and r.phantom == name and r.error),
                                   "seed000_abs_error_pct": dict(zip(KEYS, SEED000_ERRORS_PCT.get(name, (None,) * 3)))}
            for k in KEYS:
                errs = [abs(r.errors_pct[k]) for r in rs if r.errors_pct.get(k) is not None]
                vals = [float(r.measured[k]) for r in rs if r.measured.get(k) is not None]
                ent[f"mean_abs_error_pct_{k}"] = float(np.mean(errs)) if errs else None
                ent[f"cv_pct_{k}"] = (float(100 * np.std(vals) / abs(np.mean(vals))) if len(vals) > 1 and np.mean(vals)
                                      else None)
            dep = [abs(r.depth_error_mm) for r in rs if r.depth_error_mm is not None]
            ent["mean_abs_depth_error_mm"] = float(np.mean(dep)) if dep else None
            ent["flags"] = sorted({f for r in rs for f in r.flags})
            out.append(ent)
    return out


def format_table(summary: list[dict[str, Any]]) -> str:
    def f(v: float | None, fmt: str = "{:.2f}") -> str:
        return "—" if v is None else fmt.format(v)

    head = (f"{'tier':<25} {'phantom':<20} {'n':>2}  {'|P| %':>6} {'|A| %':>6} {'|V| %':>6} {'|depth| mm':>10}  "
            f"{'CV P/A/V %':>17}  {'seed 000 P/A/V %':>18}  flags")
    lines = [head, "-" * len(head)]
    for e in summary:
        cv = "/".join(f(e[f"cv_pct_{k}"], "{:.1f}") for k in KEYS)
        s0 = "/".join(f(v, "{:.2f}") for v in e["seed000_abs_error_pct"].values())
        lines.append(f"{e['tier']:<25} {e['phantom']:<20} {e['runs']:>2}  "
                     + " ".join(f"{f(e[f'mean_abs_error_pct_{k}']):>6}" for k in KEYS)
                     + f" {f(e['mean_abs_depth_error_mm']):>10}  {cv:>17}  {s0:>18}  {', '.join(e['flags']) or '-'}"
                     + (f"  ({e['failed']} failed)" if e["failed"] else ""))
    # the means the targets are stated in (Seymour phantoms; venous on P and A)
    for tier in dict.fromkeys(e["tier"] for e in summary):
        sey = [e for e in summary if e["tier"] == tier and e["phantom"].startswith("seymour")]
        if sey:
            m = [np.mean([e[f"mean_abs_error_pct_{k}"] for e in sey if e[f"mean_abs_error_pct_{k}"] is not None] or
                         [np.nan]) for k in KEYS]
            lines.append(f"{tier}: Seymour mean |error| P {m[0]:.2f} %, A {m[1]:.2f} %, V {m[2]:.2f} % "
                         "(target 1 / 2 / 3 %; seed 000: 2.82 / 5.72 / 6.49 %)")
    return "\n".join(lines)


def to_json(rows: list[Row], summary: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    return {"format": "woundscan-analysis-eval", "format_version": 1, "params": params,
            "summary": summary, "runs": [asdict(r) for r in rows]}
