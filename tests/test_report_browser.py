"""Both reports as a person sees them (issue 17.5): the scan's ``report.html`` and the analysis's
``analysis.html`` rendered in headless Chromium (Debian's ``chromium``, installed by
scripts/bootstrap.sh). A test fails on a blank page, an image that does not decode, a script error
in the console, raw keys or 16-digit floats, or simulator figures not labelled as such."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from analysis_shapes import spherical_cap_dent, write_bundle
from woundscan.acquisition.recording.bundle import BundleCloud, BundleWriter, new_scan_id
from woundscan.core import transforms as tf
from woundscan.core.types import default_calibration
from woundscan.nbv.types import Box

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (scripts/bootstrap.sh installs it)")

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1280,2000"]
LONG_FLOAT = re.compile(r"\d\.\d{7,}")


def _chromium(page: Path, profile: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *extra, page.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)


def _check_in_browser(page: Path, tmp: Path) -> np.ndarray:
    """Screenshot (non-blank), console (no script error), DOM (the page's own check: every image decoded)."""
    shot = tmp / f"{page.stem}.png"
    r = _chromium(page, tmp / "profile", "--enable-logging=stderr", "--v=0", f"--screenshot={shot}")
    console = [ln for ln in r.stderr.splitlines() if ":CONSOLE" in ln]
    assert not [ln for ln in console if re.search(r"Uncaught|Error", ln)], console
    dom = _chromium(page, tmp / "profile", "--dump-dom").stdout
    check = re.search(r'<p id="render-check"[^>]*>', dom)
    assert check, "the page's script did not run"
    assert 'data-ok="yes"' in check.group(0) and 'data-broken="0"' in check.group(0), check.group(0)
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert img is not None, f"no screenshot: {r.stderr[-2000:]}"
    assert img.shape[:2] == (2000, 1280)
    assert (img < 250).any(axis=2).mean() > 0.05, "the page renders blank"
    assert img.std() > 20, "the page renders flat"
    return img


def _decoded_images(doc: str) -> list[np.ndarray]:
    srcs = re.findall(r"src=[\"']data:image/png;base64,([^\"']+)[\"']", doc)
    imgs = [cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), cv2.IMREAD_COLOR) for b in srcs]
    assert all(i is not None and i.size for i in imgs), "an embedded image does not decode"
    assert len(imgs) == doc.count("<img"), "an <img> without an embedded picture"
    return imgs


def _scan_bundle(out: Path) -> Path:
    rng = np.random.default_rng(3)
    voi = Box(np.array([0.35, -0.10, -0.25]), np.array([0.55, 0.10, -0.05]))
    target = np.array([0.45, 0.0, -0.15])
    calib = default_calibration()
    w = BundleWriter(out, new_scan_id(), config={}, calibration=calib, voi=voi,
                     sim={"scene": "seymour-stage3", "seed": 0}, start_time=1_767_225_590.0)
    yy, xx = np.mgrid[0:120, 0:160]
    for i in range(3):
        T_bs = tf.look_at(target + np.array([0.1 * (i - 1), 0.05 * i, 0.6]), target)
        pts = target + rng.uniform(-0.05, 0.05, (2000, 3)) * [1, 1, 0.1]
        color = np.dstack([120 + 60 * np.sin(xx / 9.0), 150 + 0 * yy, 200 - yy]).astype(np.uint8)
        mask = (xx - 80) ** 2 + (yy - 60) ** 2 < 30 ** 2
        w.add_view(time_s=1_767_225_600.0 + 10 * i, q_measured=np.linspace(-0.5, 0.5, 7) + i,
                   T_base_flange=T_bs @ tf.inv(calib.T_flange_scanner), T_base_scanner=T_bs,
                   T_base_scanner_prior=T_bs, scan_points=tf.apply(tf.inv(T_bs), pts),
                   scan_normals=np.tile([0, 0, -1.0], (2000, 1)), scan_intensity=rng.uniform(0, 1, 2000),
                   color=color, depth=np.full((30, 40), 600, np.uint16), mask=mask, tissue=None,
                   coverage=0.3 * (i + 1) + 0.0691874694077337,
                   registration={"fitness": 0.9, "inlier_rmse_m": 0.0004, "accepted": True},
                   timings_s={"move": 2.0, "acquire": 1.5, "register": 0.3, "plan": 0.2})
    pts = target + rng.uniform(-0.05, 0.05, (4000, 3)) * [1, 1, 0.1]
    cloud = BundleCloud(points=pts, colors=rng.integers(0, 256, pts.shape, dtype=np.uint8),
                        normals=np.tile([0, 0, 1.0], (len(pts), 1)), labels=rng.integers(0, 4, len(pts)))
    w.finish(cloud, "no_hypotheses", end_time=1_767_225_650.0,
             metrics={"coverage@0.5mm": 0.3691874694077337, "coverage@1mm": 0.9003915810083211,
                      "coverage@2mm": 0.9532550171316692, "accuracy_rms_mm": 0.607486681907424,
                      "accuracy_points": 20991, "wound_area_mm2": 2302.4123456789})
    return out


def test_scan_report_reads_well_in_a_browser(tmp_path):
    bundle = _scan_bundle(tmp_path / "scan")
    page = bundle / "report.html"
    doc = page.read_text()
    body = re.sub(r"data:image/png;base64,[^\"']+", "", doc)
    assert not LONG_FLOAT.search(body), LONG_FLOAT.search(body).group(0)
    assert "36.9\u00a0%" in doc and "2\u2009302\u00a0mm²" in doc
    assert "coverage@0.5mm" not in doc and "wound_area_mm2" not in doc
    sim = doc[doc.index("Simulated bench only"):]
    assert "not a measurement" in sim and sim.index("2\u2009302") < sim.index("</div>")
    imgs = _decoded_images(doc)
    assert len(imgs) >= 1 + 1 + 3 + 2  # coverage, timings, 3 thumbnails, 2 model renders
    _check_in_browser(page, tmp_path)


def test_analysis_report_reads_well_in_a_browser(tmp_path):
    from woundscan.analysis.run import analyze

    a = analyze(write_bundle(tmp_path / "b", spherical_cap_dent()))
    page = a.out_dir / "analysis.html"
    doc = page.read_text()
    body = re.sub(r"data:image/png;base64,[^\"']+", "", doc)
    assert not LONG_FLOAT.search(body), LONG_FLOAT.search(body).group(0)
    assert "perimeter_mm" not in body and "Perimeter" in body and "mm² ±" in body
    assert "Simulated bench only" in body
    assert len(_decoded_images(doc)) == 3
    _check_in_browser(page, tmp_path)


def test_a_broken_picture_or_script_error_fails_the_check(tmp_path):
    """The browser check itself catches what it is for."""
    from woundscan.analysis.report import page

    bad_img = tmp_path / "bad_img.html"
    bad_img.write_bytes(page("x", "<h1>x</h1><img src='data:image/png;base64,AAAA'>" + "<p>text</p>" * 200))
    with pytest.raises(AssertionError, match="data-ok"):
        _check_in_browser(bad_img, tmp_path)
    bad_js = tmp_path / "bad_js.html"
    bad_js.write_bytes(page("x", "<h1>x</h1><script>notDefined()</script>" + "<p>text</p>" * 200))
    with pytest.raises(AssertionError, match="Uncaught"):
        _check_in_browser(bad_js, tmp_path)
