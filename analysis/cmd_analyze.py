"""``woundscan analyze BUNDLE [--out DIR] [--json] [--lid tps|quadric|delaunay] [--boundary colour|geometry]``."""

from __future__ import annotations

import json
import sys
import time

from woundscan.analysis.measure import BOUNDARY_METHODS, LID_METHODS, MeasureParams


def register(sub) -> None:
    p = sub.add_parser("analyze", help="measure the wound of a scan bundle (writes BUNDLE/analysis/)",
                       description="Offline wound analysis of one handoff bundle: perimeter, area, volume, depth, "
                                   "length, width, tissue, with uncertainties and quality flags; writes "
                                   "measurements.json, wound.ply, lid.ply, boundary.json, observation.json (FHIR R4) "
                                   "and analysis.html into BUNDLE/analysis/ (or --out). Nothing is written on error.")
    p.add_argument("bundle", nargs="?", default=None, help="the bundle directory (holds manifest.json)")
    p.add_argument("--out", default=None, help="output directory instead of BUNDLE/analysis")
    p.add_argument("--json", action="store_true", help="print measurements.json on stdout")
    p.add_argument("--lid", choices=LID_METHODS, default="tps",
                   help="virtual skin: thin-plate spline (default), quadric or the Delaunay cover through the rim")
    p.add_argument("--boundary", choices=BOUNDARY_METHODS, default=MeasureParams.boundary,
                   help="wound edge: the tight colour label's iso-line (colour, default), or that rim moved to the "
                        "lip the geometry shows where the wall is deep enough (geometry; docs/decisions/0007)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from woundscan.analysis.errors import AnalysisError
    from woundscan.analysis.run import STAGES, analyze

    if args.bundle is None:
        raise AnalysisError("no bundle given (woundscan analyze BUNDLE, or --watch DIR for the handoff service)")
    t0 = time.perf_counter()
    tty = sys.stderr.isatty()

    def progress(i: int, stage: str, detail: str) -> None:
        line = f"[{i + 1}/{len(STAGES)}] {stage}: {detail}"
        if tty:
            print(f"\r\033[K{line}", end="", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)

    a = analyze(args.bundle, args.out, MeasureParams(lid=args.lid, boundary=getattr(args, 'boundary', MeasureParams.boundary)), progress=progress)
    if tty:
        print(file=sys.stderr)
    doc = a.document
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        m = doc["measurements"]

        def v(k: str) -> str:
            return f"{m[k]['value']:.1f} ± {m[k]['uncertainty']:.1f}"

        print(f"perimeter {v('perimeter_mm')} mm, area {v('area_mm2')} mm², volume {v('volume_mm3')} mm³, "
              f"max depth {v('max_depth_mm')} mm, length {v('length_mm')} × width {v('width_mm')} mm")
        raised = [k for k, on in doc["flags"].items() if on]
        print(f"flags: {', '.join(raised) if raised else 'none'}; {len(doc['notes'])} note(s)")
        print(f"wrote {a.out_dir}/ in {time.perf_counter() - t0:.1f} s")
    return 0
