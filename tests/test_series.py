"""Issue 20: a wound's series — plots in an HTML report, one FHIR Observation per visit in a
Bundle that validates with fhir.resources (R4B), bad input refused."""

from __future__ import annotations

import json

import pytest

from analysis_shapes import spherical_cap_dent, write_bundle
from woundscan.analysis.errors import AnalysisError
from woundscan.analysis.series import series, write_series


def _visit(root, i, a, d, when):
    p = write_bundle(root / f"v{i}", spherical_cap_dent(a=a, d=d), seed=i)
    m = json.loads((p / "manifest.json").read_text())
    m["scan_id"], m["end_time_utc"] = f"scan-{i}", when
    (p / "manifest.json").write_text(json.dumps(m))
    return p


@pytest.fixture(scope="module")
def visits(tmp_path_factory):
    root = tmp_path_factory.mktemp("series")
    # given out of order: the series sorts by time
    return [_visit(root, 2, 14.0, 5.0, "2026-12-20T10:00:00Z"), _visit(root, 0, 20.0, 8.0, "2026-11-22T10:00:00Z"),
            _visit(root, 1, 17.0, 6.5, "2026-12-06T10:00:00Z")]


def test_series_report_and_fhir_bundle(visits, tmp_path):
    from fhir.resources.R4B.bundle import Bundle
    from fhir.resources.R4B.observation import Observation

    doc, files = series(visits, wound_id="W-0042")
    assert [v["scan_id"] for v in doc["visits"]] == ["scan-0", "scan-1", "scan-2"]
    areas = [v["measurements"]["area_mm2"]["value"] for v in doc["visits"]]
    assert areas[0] > areas[1] > areas[2]
    assert doc["area_reduction_pct"] == pytest.approx(100 * (1 - (14 / 20) ** 2), abs=1.0)
    out = write_series(files, tmp_path / "series")
    assert {p.name for p in out.iterdir()} == {"series.json", "series.png", "series.html", "fhir_bundle.json"}
    page = (out / "series.html").read_text()
    assert "<img" in page and "data:image/png;base64," in page and "W-0042" in page
    assert (out / "series.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    raw = json.loads((out / "fhir_bundle.json").read_text())
    b = Bundle.model_validate(raw)
    assert b.type == "collection" and len(b.entry) == 3
    codes = set()
    for e in raw["entry"]:
        o = Observation.model_validate(e["resource"])
        assert o.code.coding[0].code == "72287-6"
        codes |= {c.code.coding[0].code for c in o.component}
        assert any(i.value == "W-0042" for i in o.identifier)
    assert {"39126-8", "39125-0", "39127-6", "89260-4", "94083-3", "perimeter"} <= codes
    assert [e["resource"]["effectiveDateTime"] for e in raw["entry"]] == sorted(
        e["resource"]["effectiveDateTime"] for e in raw["entry"])


def test_series_bad_input(visits, tmp_path):
    with pytest.raises(AnalysisError, match="at least two"):
        series(visits[:1])
    with pytest.raises(AnalysisError, match="twice"):
        series([visits[0], visits[0]])
    with pytest.raises(AnalysisError, match="opaque identifier"):
        series(visits, wound_id="Mr Smith, bed 12")
    v1 = write_bundle(tmp_path / "old", spherical_cap_dent(), version=1)
    with pytest.raises(AnalysisError, match="different format versions"):
        series([visits[0], v1])


def test_cli_commands_registered():
    from woundscan.acquisition.cli import build_parser

    p = build_parser()
    for argv in (["compare", "a", "b", "--wound-id", "W1", "--json"], ["series", "a", "b", "--out", "x"],
                 ["merge", "a", "b", "--out", "m"]):
        ns = p.parse_args(argv)
        assert callable(ns.func)
