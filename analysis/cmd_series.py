"""``woundscan series BUNDLE BUNDLE… [--out DIR] [--wound-id ID]``."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("series", help="a wound's measurements over its visits (HTML plots + FHIR Bundle)",
                       description="Measure (or read BUNDLE/analysis/) each visit's bundle and write series.html "
                                   "(area, volume, depth, tissue over time with 1-sigma error bars), series.json and "
                                   "fhir_bundle.json (one FHIR R4 Observation per visit) into --out.")
    p.add_argument("bundles", nargs="+", help="the visits' bundle directories")
    p.add_argument("--out", default="series", help="output directory (default ./series)")
    p.add_argument("--wound-id", default=None,
                   help="the wound's opaque identifier from the clinician's system (never a name, bed or record number)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from woundscan.analysis.series import series, write_series

    doc, files = series(args.bundles, wound_id=args.wound_id)
    out = write_series(files, args.out)
    print(f"{len(doc['visits'])} visits, area reduction {doc['area_reduction_pct']:.1f} %; wrote {out}/series.html")
    return 0
