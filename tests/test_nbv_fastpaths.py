"""The planner's fast paths give bit for bit what the straightforward numpy they replace gives.

They exist for speed only (issue 4: planning time per iteration); the planner's decisions must not
change, so each is compared exactly (``array_equal``, NaN patterns included) with the reference
formula on random data that includes NaNs, points on the box faces and points behind the eye.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.drivers.phoxi.convert import PHOXI_M_FULL
from woundscan.core.transforms import look_at
from woundscan.nbv.scoring import prepare_targets, score_hypotheses
from woundscan.nbv.types import Box, ViewHypothesis
from woundscan.nbv.visibility import (T_SCANNER_PROJECTOR, VisibilityConfig, ZBuffer, _cos_incidence, _in_image, _lowres,
                            _stage, _to_frame, projector_intrinsics, row_norms, visible_fraction)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def _cloud(rng, n=20000):
    pts = rng.normal(size=(n, 3)) * 0.08
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[::5] = [0.0, 0.0, 1.0]
    pts[::997] = np.nan
    return pts, nrm


def test_row_norms_is_linalg_norm_bit_for_bit(rng):
    v = rng.normal(size=(200000, 3)) * rng.uniform(1e-6, 1e3, size=(200000, 1))
    assert np.array_equal(row_norms(v), np.linalg.norm(v, axis=1))
    v[::10] = np.nan
    assert np.array_equal(row_norms(v), np.linalg.norm(v, axis=1), equal_nan=True)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_box_contains_matches_the_generic_test(rng, dtype):
    box = Box(np.array([-0.5, -1.0, -0.25]), np.array([0.75, 0.25, 1.0]))  # exact in float32 too
    p = rng.normal(size=(50000, 3)).astype(dtype)
    p[::50] = np.nan
    p[1::50] = [-0.5, 0.25, 1.0]  # on the faces: inside
    ref = np.all((p >= box.lo) & (p <= box.hi), axis=-1)
    got = box.contains(p)
    assert np.array_equal(got, ref)
    assert got[1] and not got[0]
    assert bool(box.contains(np.array([0.1, 0.1, 0.1]))) and not bool(box.contains(np.array([2.0, 0.0, 0.0])))


def _stage_reference(T, K, pts, nrm, occ, cfg, camera):
    """``woundscan.nbv.visibility._stage`` as it was composed before it was inlined."""
    uv, z = K.project(_to_frame(T, pts))
    m = _in_image(uv, z, K, cfg.image_margin_px if camera else 0.0)
    if camera:
        m &= (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    cos_i = np.nan_to_num(_cos_reference(pts, nrm, T[:3, 3]), nan=-1.0)
    m &= cos_i >= math.cos(cfg.max_incidence_rad)
    if occ is None or not m.any():
        return m
    idx = np.flatnonzero(m)
    zb = ZBuffer(T, occ, _lowres(K, cfg.zbuffer_width_px))
    ok = zb.unoccluded(pts[idx], cos_i[idx], cfg.depth_tolerance_m, cfg.max_incidence_rad)
    m[idx[~ok]] = False
    return m


def _cos_reference(points, normals, eye):
    ray = eye - points
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("ij,ij->i", normals, ray) / np.linalg.norm(ray, axis=1)


def test_inlined_stage_and_incidence_match_their_reference(rng):
    pts, nrm = _cloud(rng)
    occ = (rng.normal(size=(30000, 3)) * 0.08).astype(np.float32)
    seen = 0
    for trial in range(12):
        T = look_at(rng.normal(size=3) * 0.3 + [0.0, 0.0, 0.65], rng.normal(size=3) * 0.02)
        cfg = VisibilityConfig(image_margin_px=5.0 * (trial % 3))
        assert np.array_equal(_cos_incidence(pts, nrm, T[:3, 3]),
                              np.nan_to_num(_cos_reference(pts, nrm, T[:3, 3]), nan=-1.0))
        for K, camera, Te in ((PHOXI_M_FULL, True, T),
                              (projector_intrinsics(PHOXI_M_FULL), False, T @ T_SCANNER_PROJECTOR)):
            for o in (occ, None):
                got = _stage(Te, K, pts, nrm, o, cfg, camera)
                assert np.array_equal(got, _stage_reference(Te, K, pts, nrm, o, cfg, camera))
                seen += int(got.sum())
    assert seen > 1000  # the poses do see part of the cloud


def _zbuffer_reference(T, occ, K):
    depth = np.full(K.width * K.height, np.inf, dtype=np.float32)
    R, t = T[:3, :3], T[:3, 3]
    P = (K.K @ R.T).astype(np.float32)
    h = occ @ P.T
    h += (-(K.K @ R.T) @ t).astype(np.float32)
    z = h[:, 2]
    ok = z > 0.05
    with np.errstate(invalid="ignore", divide="ignore"):
        col = np.floor(h[:, 0] / z + 0.5)
        row = np.floor(h[:, 1] / z + 0.5)
    ok &= (col >= 0) & (col < K.width) & (row >= 0) & (row < K.height)
    np.minimum.at(depth, row[ok].astype(np.int64) * K.width + col[ok].astype(np.int64), z[ok])
    return depth


@pytest.mark.parametrize("width", [100, 344, 2064])
def test_zbuffer_cells_match_the_two_index_formula(rng, width):
    K = _lowres(PHOXI_M_FULL, width)
    for _ in range(5):
        occ = (rng.normal(size=(40000, 3)) * 0.1).astype(np.float32)
        T = look_at(rng.normal(size=3) * 0.2 + [0.0, 0.0, 0.65], rng.normal(size=3) * 0.02)
        got = ZBuffer(T, occ, K).depth
        assert np.array_equal(got, _zbuffer_reference(T, occ, K))
        assert np.isfinite(got).sum() > 100


def test_prepared_targets_score_like_unprepared(rng):
    pts, nrm = _cloud(rng, 12000)
    pts = pts[np.isfinite(pts).all(axis=1)]
    nrm = nrm[: len(pts)]
    w = rng.uniform(0.5, 9.0, size=len(pts))

    def hyps():
        return [ViewHypothesis(look_at(rng_h.normal(size=3) * 0.2 + [0.0, 0.0, 0.65], np.zeros(3)), np.zeros(3),
                               "frontier", size=10 + i) for i in range(6)]

    rng_h = np.random.default_rng(3)
    a = score_hypotheses(hyps(), pts, nrm, pts[::3], None, seed=2, weights=w)
    rng_h = np.random.default_rng(3)
    prep = prepare_targets(pts, nrm, None, 2, w)
    assert len(prep.sel) == 8000 and prep.scale > 1.0
    b = score_hypotheses(hyps(), pts, nrm, pts[::3], None, seed=2, weights=w, prepared=prep)
    assert [(h.visible, h.score) for h in a] == [(h.visible, h.score) for h in b]
    assert max(h.visible for h in a) > 0


def test_visible_fraction_with_a_float32_occluder_cloud_matches_float64(rng):
    pts, nrm = _cloud(rng, 8000)
    occ = (rng.normal(size=(20000, 3)) * 0.08).astype(np.float32)
    T = look_at(np.array([0.05, 0.0, 0.65]), np.zeros(3))
    a = visible_fraction(T, pts, nrm, occ, roll_samples=2)
    b = visible_fraction(T, pts, nrm, occ.astype(np.float64), roll_samples=2)
    assert np.array_equal(a, b) and a.sum() > 0


class _ReferenceMemory:
    """``woundscan.nbv.reachability._OutcomeMemory`` as first written: one vstack per outcome, one Python loop
    over the seed groups per query."""

    def __init__(self):
        self.eye, self.axis, self.ok = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=bool)
        self.seeds, self.group = [], np.zeros(0, dtype=np.int64)

    def add(self, T, seed, ok):
        for i, s in enumerate(self.seeds):
            if (s is None and seed is None) or (s is not None and seed is not None and np.array_equal(s, seed)):
                g = i
                break
        else:
            self.seeds.append(None if seed is None else seed.copy())
            g = len(self.seeds) - 1
        self.eye, self.axis = np.vstack([self.eye, T[:3, 3]]), np.vstack([self.axis, T[:3, 2]])
        self.ok, self.group = np.append(self.ok, ok), np.append(self.group, g)

    def likely_unreachable(self, T, seed, cfg):
        if not len(self.ok):
            return False
        comp = np.zeros(len(self.seeds), dtype=bool)
        for i, s in enumerate(self.seeds):
            comp[i] = (s is None and seed is None) if (s is None or seed is None) else \
                float(np.max(np.abs(s - seed))) <= cfg.memory_seed_tolerance_rad
        sel = comp[self.group]
        if not sel.any():
            return False
        d = np.linalg.norm(self.eye[sel] - T[:3, 3], axis=1)
        ang = np.arccos(np.clip(self.axis[sel] @ T[:3, 2], -1.0, 1.0))
        ok = self.ok[sel]
        r, a, k = cfg.memory_radius_m, cfg.memory_axis_rad, cfg.memory_clear_factor
        if int(np.count_nonzero(~ok & (d <= r) & (ang <= a))) < cfg.memory_min_failures:
            return False
        return not bool(np.any(ok & (d <= k * r) & (ang <= k * a)))


def test_reachability_memory_answers_like_its_reference(rng):
    from woundscan.nbv.reachability import ReachabilityConfig, _OutcomeMemory

    cfg = ReachabilityConfig()
    centre = np.array([0.4, 0.0, 0.3])
    seeds = [None] + [rng.uniform(-2.0, 2.0, 7) for _ in range(4)]
    seeds.append(seeds[1] + 0.1)  # within memory_seed_tolerance_rad of another group's seed
    seeds.append(np.where(np.arange(7) == 3, np.nan, seeds[2]))  # a NaN seed matches nothing

    def pose():
        # two regions of view space 0.8 m apart: one the IK mostly fails on, one it mostly solves
        side = 1.0 if rng.random() < 0.5 else -1.0
        eye = centre + [0.0, 0.4 * side, 0.3] + rng.normal(size=3) * 0.04
        return look_at(eye, centre + rng.normal(size=3) * 0.02)

    mem, ref = _OutcomeMemory(), _ReferenceMemory()
    answers = []
    for step in range(700):  # past several doublings of the memory's arrays
        T, seed = pose(), seeds[int(rng.integers(len(seeds)))]
        got, want = mem.likely_unreachable(T, seed, cfg), ref.likely_unreachable(T, seed, cfg)
        assert got == want, step
        answers.append(got)
        ok = bool(rng.random() < (0.03 if T[1, 3] > 0 else 0.7))
        mem.add(T, seed, ok)
        ref.add(T, seed, ok)
    assert 0 < sum(answers) < len(answers)  # both answers occur
    # array_equal never matches a NaN seed: each of its outcomes makes a group of its own, in both
    assert mem._n == 700 and len(mem._seeds) == len(ref.seeds) > len(seeds)
