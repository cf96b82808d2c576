"""Max depth on a noisy wound bed (docs/decisions/0008): the deepest single vertex is the noisiest one,
so the depth is read off a local quadric of the bed; checked against the shapes' analytic depth."""

from __future__ import annotations

import numpy as np
import pytest

from analysis_shapes import SHAPES, fused_cloud, write_cloud_bundle
from woundscan.analysis.bundle_io import load_bundle
from woundscan.analysis.measure import MeasureParams, measure

NOISE_MM = 0.3  # the bench's glossy beds measure 0.26-0.32 mm per fused point, white


def _measure(tmp_path, name, noise, seed, **kw):
    shape = SHAPES[name]()
    P, N, T, W = fused_cloud(shape, bed_noise_mm=noise, seed=seed)
    b = write_cloud_bundle(tmp_path / f"{name}-{noise}-{seed}", name, P, N, T, W, shape.truth)
    return measure(load_bundle(b), MeasureParams(**kw)), shape.truth


@pytest.mark.parametrize("name", ["spherical_cap", "ellipsoidal_bowl_cylinder"])
def test_max_depth_on_a_noisy_bed_is_not_biased_deep(tmp_path, name):
    errs, raw = [], []
    for seed in (0, 1):
        r, truth = _measure(tmp_path, name, NOISE_MM, seed)
        errs.append(r.values["max_depth_mm"] - truth["max_depth_mm"])
        r0, _ = _measure(tmp_path, name, NOISE_MM, seed, depth_fit_mm=0.0)
        raw.append(r0.values["max_depth_mm"] - truth["max_depth_mm"])
        # the reported uncertainty covers the error
        assert abs(errs[-1]) <= 2 * r.uncertainty["max_depth_mm"], (errs, r.uncertainty["max_depth_mm"])
    # the deepest vertex overshoots (the mechanism: +0.42 ... +0.57 mm here); the fitted bed far less
    # (+0.19 ... +0.35 mm: a fitted value's noise still peaks over the many candidates of a smooth bowl)
    assert np.mean(raw) > 0.35, raw
    assert np.mean(raw) - np.mean(errs) >= 0.1, (raw, errs)
    assert max(abs(e) for e in errs) <= 0.4, errs


@pytest.mark.parametrize("name", ["spherical_cap", "ellipsoidal_bowl_cylinder"])
def test_max_depth_on_an_exact_bed_keeps_the_peak(tmp_path, name):
    r, truth = _measure(tmp_path, name, 0.0, 0)
    assert abs(r.values["max_depth_mm"] - truth["max_depth_mm"]) <= 0.08, r.values["max_depth_mm"]
    # the deepest point reported is where the shape is deepest (its centre), on the fitted bed
    from analysis_shapes import to_shape_mm

    c = to_shape_mm(r.frame.to_base(r.deepest_local[None, :]) * 1e-3)[0]
    assert np.hypot(c[0], c[1]) < 3.0, c
    assert c[2] == pytest.approx(-truth["max_depth_mm"], abs=0.15)


def test_flat_noisy_patch_depth_is_the_noise_less_of_it(tmp_path):
    """A flat bed is all candidates: its fitted max is still +0.56 ... +0.67 mm at 0.3 mm noise (the
    deepest vertex +0.84 ... +0.97 mm); the known limit of a fixed window (docs/decisions/0008)."""
    r, _ = _measure(tmp_path, "flat_patch", NOISE_MM, 0)
    r0, _ = _measure(tmp_path, "flat_patch", NOISE_MM, 0, depth_fit_mm=0.0)
    d, d0 = r.values["max_depth_mm"], r0.values["max_depth_mm"]
    assert d <= 0.75 and d0 - d >= 0.15, (d, d0)
