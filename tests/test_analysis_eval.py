"""``woundscan analyze-eval`` (issue 17.7): the synthetic tier on one small phantom, the table and the JSON."""

from __future__ import annotations

import json

import numpy as np

from woundscan.acquisition.cli import main
from woundscan.acquisition.simbench import analysis_eval as ev


def test_spoiled_labels_grow_the_wound_and_move_points():
    P, N, T, truth = ev.phantom_views_cloud("vinnie-neuropathic")
    P2, lab = ev.spoil_labels(P, N, T, inflate_mm=1.5, noise_mm=0.3, flip=0.0, seed=0)
    assert lab.sum() > (T >= 1).sum() and np.all(lab[T >= 1] == 1)
    assert 0.2 < np.std(np.einsum("ij,ij->i", P2 - P, N)) < 0.4
    assert truth["area_mm2"] > 100 and "rim_base" not in truth


def test_synthetic_tier_table_and_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["analyze-eval", "--tier", "synthetic", "--phantom", "vinnie-neuropathic",
                 "--workdir", str(tmp_path / "w"), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "synthetic exact" in table and "synthetic inflated+noisy" in table and "seed 000 P/A/V %" in table
    doc = json.loads(out.read_text())
    assert doc["format"] == "woundscan-analysis-eval" and len(doc["runs"]) == 2
    exact = next(r for r in doc["runs"] if r["tier"] == "synthetic exact")
    assert not exact["error"]
    assert abs(exact["errors_pct"]["area_mm2"]) < 5.0 and abs(exact["errors_pct"]["perimeter_mm"]) < 5.0
    assert abs(exact["depth_error_mm"]) < 1.0
    spoiled = next(r for r in doc["runs"] if r["tier"] == "synthetic inflated+noisy")
    assert spoiled["measured"]["area_mm2"] > exact["measured"]["area_mm2"]  # the inflated label is bigger


def test_end_to_end_scans_take_the_given_config(tmp_path, monkeypatch, capsys):
    """`--config` reaches every end-to-end scan (a shared host needs bench.toml's timing limits); a
    missing file is named before any scan starts."""
    from pathlib import Path

    seen = []

    def fake_tier(phantoms, seeds, workdir, *, extra_args=None, log=print):
        seen.append((phantoms, seeds, list(extra_args or [])))
        return []

    monkeypatch.setattr(ev, "end_to_end_tier", fake_tier)
    bench = Path(__file__).resolve().parents[1] / "bench.toml"
    main(["analyze-eval", "--tier", "end-to-end", "--e2e-phantom", "seymour-stage3", "--seeds", "0",
          "--config", str(bench), "--workdir", str(tmp_path)])
    assert seen == [(["seymour-stage3"], [0], ["--config", str(bench)])]
    assert main(["analyze-eval", "--tier", "end-to-end", "--config", str(tmp_path / "nope.toml")]) == 1
    assert "nope.toml: no such file" in capsys.readouterr().err and len(seen) == 1
