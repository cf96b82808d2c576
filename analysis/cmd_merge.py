"""``woundscan merge BUNDLE BUNDLE… --out BUNDLE``."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("merge", help="fuse scans of one wound (patient or robot moved between) into one bundle",
                       description="Register every bundle onto the first on the periwound skin (robot pose prior, "
                                   "FPFH + RANSAC, robust ICP), refuse a pair whose skin does not agree, and fuse the "
                                   "clouds into a new bundle of the same format with all views, the transforms and "
                                   "the residuals; run `woundscan analyze` on it.")
    p.add_argument("bundles", nargs="+", help="the bundles (the first is the reference frame)")
    p.add_argument("--out", required=True, help="the merged bundle's directory (must not exist)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from woundscan.analysis.merge import merge

    m = merge(args.bundles, args.out)
    for s in m["sources"][1:]:
        r = s["registration"]
        print(f"{s['scan_id']}: skin {r['skin_rms_mm']:.2f} mm RMS, {r['skin_fitness']:.0%} within 1.5 mm "
              f"(start {r['start']})")
    print(f"wrote {args.out}/ (woundscan analyze {args.out})")
    return 0
