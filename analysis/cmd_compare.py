"""``woundscan compare OLD NEW [--out DIR] [--json] [--wound-id ID]``."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("compare", help="compare two visits of one wound (aligned on the periwound skin)",
                       description="Measure two bundles of the same wound, align the later one onto the earlier on "
                                   "the periwound skin (FPFH + RANSAC, robust ICP) and report the change in perimeter, "
                                   "area, volume and depth, the area reduction, the tissue change and a signed "
                                   "depth-change map; writes comparison.json, depth_change.npz/.png and "
                                   "comparison.html into NEW/comparison (or --out). A pair whose skin does not agree "
                                   "is refused with the residual.")
    p.add_argument("old", help="the earlier bundle")
    p.add_argument("new", help="the later bundle")
    p.add_argument("--out", default=None, help="output directory (default NEW/comparison)")
    p.add_argument("--json", action="store_true", help="print comparison.json on stdout")
    p.add_argument("--wound-id", default=None,
                   help="the wound's opaque identifier from the clinician's system (never a name, bed or record number)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from pathlib import Path

    from woundscan.analysis.compare import compare, write_comparison

    c = compare(args.old, args.new, wound_id=args.wound_id)
    out = write_comparison(c, args.out if args.out is not None else Path(args.new) / "comparison")
    doc = c.document
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        ch = doc["changes"]
        print(f"area {ch['area_mm2']['old']:.0f} → {ch['area_mm2']['new']:.0f} mm² (reduction "
              f"{doc['area_reduction_pct']:.1f} %), volume {ch['volume_mm3']['change_pct']:+.1f} %, max depth "
              f"{ch['max_depth_mm']['change']:+.1f} mm, perimeter {ch['perimeter_mm']['change']:+.1f} mm")
        print(f"skin alignment {doc['registration']['skin_rms_mm']:.2f} mm RMS; wrote {out}/")
    return 0
