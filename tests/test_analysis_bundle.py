"""Bundle format 2 as the analysis reads it: the writer's new fields and files, the tight labels
voted onto the fused cloud, the bench's complete ground truth."""

from __future__ import annotations

import json

import cv2
import numpy as np

from woundscan.acquisition.recording.bundle import FORMAT_VERSION, BundleCloud, BundleWriter
from woundscan.acquisition.station.colour_labels import ColourView, fuse_colour_labels
from woundscan.analysis.bundle_io import load_bundle
from woundscan.core import transforms as tf
from woundscan.core.types import CameraIntrinsics, default_calibration


def test_format_2_fields_and_files_round_trip_to_the_analysis_reader(tmp_path):
    rng = np.random.default_rng(3)
    w = BundleWriter(tmp_path / "b", "test-scan", sim={"scene": "x", "ground_truth": {"area_mm2": 1.0}})
    target = np.array([0.45, 0.0, -0.15])
    T_bs = tf.look_at(target + [0, 0, 0.6], target)
    mask = np.zeros((90, 160), bool)
    mask[30:60, 50:110] = True
    tight = np.zeros_like(mask)
    tight[35:55, 60:100] = True
    w.add_view(time_s=1.0, q_measured=np.zeros(7), T_base_flange=np.eye(4), T_base_scanner=T_bs,
               scan_points=tf.apply(tf.inv(T_bs), target + rng.uniform(-0.05, 0.05, (500, 3))),
               color=np.zeros((90, 160, 3), np.uint8), mask=mask, mask_tight=tight)
    n = 400
    pts = target + rng.uniform(-0.05, 0.05, (n, 3)) * [1, 1, 0.1]
    lab = rng.integers(0, 3, n)
    lt = np.where(lab >= 1, rng.integers(-1, 2, n), 0)
    w.finish(BundleCloud(points=pts, normals=np.tile([0, 0, 1.0], (n, 1)), labels=lab, labels_tight=lt,
                         tissue=rng.integers(-1, 4, n), n_views=rng.integers(1, 5, n)), "done", report=False)
    m = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert m["format_version"] == FORMAT_VERSION == 2
    assert m["conventions"]["label_unseen"] == -1 and "label_tight" in m["conventions"]["cloud_fields"]
    assert m["cloud"]["properties"][-3:] == ["label_tight", "tissue", "n_views"]
    assert m["views"][0]["files"]["mask_tight"] == "views/000/mask_tight.png"
    png = cv2.imread(str(tmp_path / "b" / "views/000/mask_tight.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(png > 0, tight)
    if (lt >= 1).any():
        data = load_bundle(tmp_path / "b")
        np.testing.assert_array_equal(data.wound_label, lt)
        assert data.n_views is not None and not data.warnings


def test_tight_labels_are_voted_by_the_views_that_see_each_point():
    # a flat patch of skin 0.5 m below two colour cameras; the tight mask covers the image centre
    intr = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    cal = default_calibration()
    T_cs = tf.inv(cal.T_flange_color) @ cal.T_flange_scanner
    g = np.linspace(-0.1, 0.1, 81)
    X, Y = np.meshgrid(g, g)
    pts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    views = []
    for dx in (-0.02, 0.02):
        T_bc = tf.look_at(np.array([dx, 0.0, 0.5]), np.array([dx, 0.0, 0.0]))
        T_bs = T_bc @ T_cs  # the scanner placed so that this colour camera looks straight down
        u, v = np.meshgrid(np.arange(320), np.arange(240))
        tight = (np.abs(u - 159.5) < 30) & (np.abs(v - 119.5) < 30)
        tissue = np.where(tight, 2, 0).astype(np.uint8)
        views.append(ColourView(T_bs, T_cs, intr, tight, tissue))
    label, tissue = fuse_colour_labels(pts, views)
    # 30 px at 300 px/0.5 m = 50 mm half width: the middle is wound (class 2) in both views
    centre = np.linalg.norm(pts[:, :2], axis=1) < 0.02
    assert (label[centre] == 2).all() and (tissue[centre] == 2).all()
    far = np.abs(pts[:, 0]) > 0.08
    assert (label[far] <= 0).all()
    outside_both = (np.abs(pts[:, 0]) > 0.075) | (np.abs(pts[:, 1]) > 0.06)
    assert (label[outside_both] <= 0).all()
    # a view whose detector found nothing does not outvote one that found the wound
    blind = ColourView(views[0].T_base_scanner, views[0].T_color_scanner, intr, None, None)
    lab2, _ = fuse_colour_labels(pts, [views[0], blind, blind])
    lab1, _ = fuse_colour_labels(pts, [views[0]])
    np.testing.assert_array_equal(lab2, lab1)
    # no views at all: everything unseen
    lab0, tis0 = fuse_colour_labels(pts, [])
    assert (lab0 == -1).all() and (tis0 == -1).all()
