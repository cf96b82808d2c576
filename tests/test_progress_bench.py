"""The live progress figure (issue 18.5, ``woundscan.nbv.progress``) against the truth, over real bench
scans: ``woundscan scan --sim`` end to end, one scan per case, then the bundle read back.

The figure (1 − predicted missing wound area ÷ predicted wound area, truth-free) is recorded per view
in ``manifest.json`` (``views[].extra.progress``); the bench records the truth of the whole scan
(``metrics["coverage@1mm"]``, the fused cloud against the phantom) and the phantom itself
(``sim.scene``, ``sim.seed``). The true coverage *after each view* is rebuilt here from the bundle:
the union of the accepted views' own points (``views/NNN/scan.ply``) inside the volume of interest,
each placed where the finished model has it — a view taken before the in-scan hand-eye estimate
(``registration.anchor.hand_eye_applied`` false) is re-placed with the hand-eye the last view was
registered with, since the model moved those views when the estimate was made — against the
phantom's wound samples, DESIGN.md's coverage@1 mm. Its last value is checked against the bench's
own figure, so the reconstruction is known to be the bench's truth.

Asserted: over a scan whose true coverage rises, the figure falls by no more than
progress_truth.STEP_TOLERANCE from one view to the next, ends no lower than it began, and ends within
FINAL_TOLERANCE of the true coverage (wider than the issue's 5 points: see the measured spread there)
— here on a shape that is none of the built-in phantoms (an oval crater 4.5 mm deep on the Vinnie
leg, undermined on one side, built with the phantom spec builder), and on seymour-stage3 in the e2e
scan test (tests/test_e2e_scan.py), which runs that scan anyway.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from progress_truth import check_progress_tracks_truth

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = [sys.executable, "-m", "woundscan.acquisition.cli"]
# bench.toml's arm-server watchdog is 0.5 s; the server counts sim seconds, so at time scale X it is
# set to 0.5·X sim seconds (the same 0.5 s of wall time, what the bench's timing check asks for). 4 is
# the most bench.toml's 2 s lease allows; beyond it the moves (6 s of a 70–110 s scan at 4) are not
# where the time goes — registration, planning and the PhoXi renders are wall time.
TIME_SCALE = 4.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


def leg_crater_scene(path: Path) -> Path:
    """A wound none of the built-in phantoms has: an oval crater 4.5 mm deep (34 × 23 mm) on the
    Vinnie leg, steep-walled, undermined 4 mm on one side, stage-3 tissue."""
    from woundscan.mocks.phantoms import build_spec
    from woundscan.mocks.phantoms.catalog import VENOUS_LARGE, _leg, _on_leg
    from woundscan.mocks.phantoms.geometry import RimSpec, WoundSpec
    from woundscan.mocks.scene import save_scene

    d = np.radians
    wound = WoundSpec(name="leg-crater", center_xy=_on_leg(_leg, 0.01, 24.0), orientation_rad=d(25),
                      rim=RimSpec(a_m=0.017, b_m=0.0115, harmonics=((2, 0.06, 0.7), (5, 0.03, 1.9))),
                      depth_m=0.0045, wall_run=0.25, bowl_m=0.0012, bowl_center=(0.003, 0.0),
                      undermine=((d(120), d(30), 0.004),), bumps_m=0.0002, bumps_scale_m=0.003, tissue="stage3")
    spec = replace(VENOUS_LARGE, name="test-leg-crater", description="test shape: an oval crater 4.5 mm deep on the leg",
                   wounds=(wound,), wound_base_xy=(0.46, 0.02), yaw_rad=d(3),
                   reference={"perimeter_mm": None, "area_mm2": None, "volume_mm3": None})
    scene, _ = build_spec(spec, 0)
    return save_scene(scene, path)


def run_bench_scan(tmp_path: Path, config: Path, scene: str) -> Path:
    out = tmp_path / "scans"
    cmd = [*WOUNDSCAN, "scan", "--sim", "--config", str(config), "--scene", scene, "--seed", "1",
           "--time-scale", f"{TIME_SCALE:g}", "--set", f"sim.arm_server.watchdog_timeout_s={0.5 * TIME_SCALE:g}",
           "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=800)
    assert r.returncode == 0, f"scan failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    bundles = sorted(p for p in out.iterdir() if (p / "manifest.json").exists())
    assert len(bundles) == 1, bundles
    return bundles[0]


@pytest.mark.timeout(900)
def test_progress_tracks_true_coverage_on_a_new_shape(tmp_path, e2e_timing_config):
    scene = leg_crater_scene(tmp_path / "leg-crater.ply")
    bundle = run_bench_scan(tmp_path, e2e_timing_config, str(scene))
    check_progress_tracks_truth(bundle, str(scene), tmp_path / "progress.json")
