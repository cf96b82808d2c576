"""Planner, reachability selection, stop rules and baselines — on synthetic scans with a fake robot.

The fake model ray-casts a height-field "wound" (``test_nbv_hypotheses.SynthScan``) and classifies
points by density the way seed 001 describes; the fake robot reaches poses whose optical axis is
within a cone of straight down (and optionally not beyond some x), like an arm over a bed.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from woundscan.core.transforms import look_at
from woundscan.nbv.baselines import dense_view_samples, hemisphere_views, random_views, reachable_views
from woundscan.nbv.planner import NbvPlanner, PlannerConfig, step_targets
from woundscan.nbv.registration import rotation_conditioning_deg
from woundscan.nbv.reachability import (ReachabilityChecker, ReachabilityConfig, SelectionStats, spherical_alternatives,
                              too_similar)
from woundscan.nbv.types import Box, EdgePoints, PointClass, ViewData, ViewHypothesis
from test_nbv_hypotheses import WOUND, SynthScan, heightfield_mesh

UP = np.array([0.0, 0.0, 1.0])


def GainConfig(**kw) -> PlannerConfig:
    """The planner with the proxy-target gain rule these tests are about (``nv_mode="gain"``; the
    default, ``"surface"``, has its own tests in ``test_nbv_surface_gain``), unless ``nv_mode`` is given."""
    kw.setdefault("nv_mode", "gain")
    return PlannerConfig(**kw)


def pit_z(radius=0.025, depth=0.015, wall=0.003):
    """A round cavity with steep (≈ 79°) walls: the top view cannot measure them."""
    def f(X, Y):
        return -depth * np.clip((radius - np.hypot(X, Y)) / wall, 0.0, 1.0)
    return f


class FakeModel:
    """Accumulates ray-cast scans; density classes on a 1 mm voxel sampling (seed 001 rules)."""

    def __init__(self, v, t, voi, width_px=344):
        self.v, self.t, self.voi, self.width_px = v, t, voi, width_px
        self.views: list[ViewData] = []
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self.classes = np.zeros(0, np.int32)
        self._edge = np.zeros(0, bool)
        self._vidx = np.zeros(0, np.int32)
        self._px = np.zeros((0, 2), np.int32)
        self.classify_calls = 0

    def add_scan(self, T):
        s = SynthScan(self.v, self.t, T, len(self.views), self.width_px)
        vd = ViewData(len(self.views), s.points.astype(np.float32), s.normals.astype(np.float32), s.pixels,
                      s.valid.shape, T)
        vd.T_base_scanner = T  # registration is exact here
        self.views.append(vd)
        self.points = np.vstack([self.points, s.points])
        self.normals = np.vstack([self.normals, s.normals])
        self._edge = np.concatenate([self._edge, s.edge])
        self._vidx = np.concatenate([self._vidx, np.full(len(s.points), vd.index, np.int32)])
        self._px = np.vstack([self._px, s.pixels])

    def classify(self, radius=0.003, core=12):
        self.classify_calls += 1
        keys = np.floor(self.points / 0.001).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        cnt = cKDTree(self.points[first]).query_ball_point(self.points, radius, return_length=True)
        is_core = cnt >= core
        cls = np.where(is_core, PointClass.CORE, PointClass.OUTLIER).astype(np.int32)
        if (~is_core).any():
            near_out = cKDTree(self.points[~is_core]).query_ball_point(self.points, radius, return_length=True) > 0
            cls[is_core & near_out] = PointClass.FRONTIER
        cls[self._edge] = PointClass.EDGE
        self.classes = cls
        return cls

    def edge_points(self):
        e = self._edge
        return EdgePoints(self.points[e], self.normals[e], self._vidx[e], self._px[e])


class FakeReach:
    """Reachable when the optical axis is within ``max_polar_deg`` of straight down (and eye x ≤ x_max)."""

    def __init__(self, max_polar_deg=65.0, x_max=None):
        self.cos_max = math.cos(math.radians(max_polar_deg)) if max_polar_deg >= 0 else 2.0
        self.x_max = x_max
        self.calls = 0
        self.seeds = []

    def solve(self, T, q_seed=None):
        self.calls += 1
        self.seeds.append(None if q_seed is None else np.array(q_seed))
        if -T[2, 2] < self.cos_max:
            return None
        if self.x_max is not None and T[0, 3] > self.x_max:
            return None
        return np.r_[T[:3, 3], T[:3, 2], 0.0]


@pytest.fixture(scope="module")
def pit():
    v, t = heightfield_mesh(pit_z(), half_extent_m=0.06, step_m=0.0005)
    wound = np.hypot(*(v[:, :2] - WOUND[:2]).T) < 0.028
    return v, t, v[wound]


def _voi():
    return Box(WOUND - [0.04, 0.04, 0.03], WOUND + [0.04, 0.04, 0.01])


def _coverage(model, gt):
    d, _ = cKDTree(model.points).query(gt)
    return float((d < 0.001).mean())


def run_loop(pit, max_views=6, reach=None, config=None):
    v, t, gt = pit
    model = FakeModel(v, t, _voi())
    planner = NbvPlanner(config or GainConfig(max_views=max_views), reach or FakeReach())
    r = planner.initial_view(WOUND, UP)
    covs, results = [], []
    while r.next_view is not None:
        model.add_scan(r.next_view.T_base_scanner)
        covs.append(_coverage(model, gt))
        r = planner.plan(model, elapsed_s=0.0)
        results.append(r)
    return planner, model, covs, results


# ------------------------------------------------------------------------------------ initial view

def test_initial_view_is_perpendicular_at_best_standoff():
    reach = FakeReach()
    r = NbvPlanner(GainConfig(), reach).initial_view(WOUND, UP)
    h = r.next_view
    assert not r.stop.stop and h.kind == "initial" and h.q is not None
    assert np.allclose(h.T_base_scanner[:3, 3], WOUND + 0.65 * UP)
    assert np.allclose(h.T_base_scanner[:3, 2], -UP)
    assert reach.calls == 1


def test_initial_view_falls_back_to_the_closest_reachable_spherical_pose():
    tilt = math.radians(40)
    normal = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    reach = FakeReach(max_polar_deg=25)
    r = NbvPlanner(GainConfig(), reach).initial_view(WOUND, normal)
    h = r.next_view
    assert h.kind == "spherical" and h.q is not None
    eye = h.T_base_scanner[:3, 3]
    assert np.linalg.norm(eye - WOUND) == pytest.approx(0.65)  # the own standoff comes first in a ring
    assert np.allclose(h.T_base_scanner[:3, 2], (WOUND - eye) / 0.65)  # looks at the wound
    # it is the first reachable alternative in ring order, and no smaller ring had one
    base = ViewHypothesis(look_at(WOUND + 0.65 * normal, WOUND), WOUND, "initial")
    alts = spherical_alternatives(base)
    ok = [a for a in alts if -a.T_base_scanner[2, 2] >= math.cos(math.radians(25))]
    assert np.allclose(ok[0].T_base_scanner, h.T_base_scanner)
    r_eye = np.linalg.norm(eye - WOUND)
    off = math.degrees(math.acos(np.clip((eye - WOUND) @ normal / r_eye, -1, 1)))
    assert off == pytest.approx(20.0, abs=1e-6) or off == pytest.approx(30.0, abs=1e-6)
    first_ok_ring = min(math.degrees(math.acos(np.clip((a.T_base_scanner[:3, 3] - WOUND) @ normal
                                                       / np.linalg.norm(a.T_base_scanner[:3, 3] - WOUND), -1, 1)))
                        for a in ok)
    assert off == pytest.approx(first_ok_ring, abs=1e-6)


def test_initial_view_unreachable_everywhere_stops():
    r = NbvPlanner(GainConfig(), FakeReach(max_polar_deg=-1)).initial_view(WOUND, UP)
    assert r.next_view is None and r.stop.stop and r.stop.reason == "none_reachable"


# ------------------------------------------------------------------------------------ the NBV loop

def test_nbv_loop_on_a_steep_walled_pit_covers_what_the_top_view_misses(pit):
    planner, model, covs, results = run_loop(pit, max_views=6)
    assert covs[0] < 0.7  # the top view misses the steep walls and the projector shadow
    assert covs[-1] > 0.93 and covs[-1] - covs[0] > 0.25
    assert np.all(np.diff(covs) >= 0)
    assert len(model.views) == 6 and results[-1].stop.reason == "view_budget"
    # every issued view differs from all earlier ones (position or axis)
    T = [h.T_base_scanner for h in planner.issued]
    for i in range(1, len(T)):
        assert not too_similar(T[i], T[:i], planner.config.reachability)
    # the first planned views look obliquely into the pit (that is where the missing surface is)
    polar = [math.degrees(math.acos(-t[2, 2])) for t in T[1:]]
    assert min(polar[:3]) > 15
    r = results[0]
    assert {"classify", "frontier", "dplanes", "scoring", "reachability", "total"} <= set(r.timings_s)
    # best first among those scored exactly (the rest keep their occlusion-free bound and follow)
    head = [h.score for h in r.hypotheses[:planner.config.scoring.max_exact_hypotheses]]
    assert head == sorted(head, reverse=True)
    assert model.classify_calls == 5


def test_nbv_loop_is_deterministic(pit):
    a = run_loop(pit, max_views=3)[0]
    b = run_loop(pit, max_views=3)[0]
    assert len(a.issued) == len(b.issued) == 3
    for x, y in zip(a.issued, b.issued):
        assert np.abs(x.T_base_scanner - y.T_base_scanner).max() < 1e-9


def test_reachability_is_seeded_with_the_previous_joint_solution(pit):
    reach = FakeReach()
    planner, _, _, _ = run_loop(pit, max_views=3, reach=reach)
    assert reach.seeds[0] is None
    first_q = planner.issued[0].q
    assert any(s is not None and np.allclose(s, first_q) for s in reach.seeds[1:])


def test_time_and_view_budgets(pit):
    v, t, _ = pit
    model = FakeModel(v, t, _voi())
    model.add_scan(look_at(WOUND + 0.65 * UP, WOUND))
    p = NbvPlanner(GainConfig(time_budget_s=10.0), FakeReach())
    r = p.plan(model, elapsed_s=10.0)
    assert r.stop.reason == "time_budget" and r.next_view is None and model.classify_calls == 0
    p = NbvPlanner(GainConfig(max_views=1), FakeReach())
    assert p.plan(model, elapsed_s=0.0).stop.reason == "view_budget"
    p = NbvPlanner(GainConfig(max_views=2), FakeReach())
    assert p.plan(model, elapsed_s=0.0).next_view is not None


def test_a_refused_view_is_not_counted_against_the_view_budget(pit):
    """max_views 3 gave 2 views when the gate refused one move: the refused view counted as taken."""
    v, t, _ = pit
    model = FakeModel(v, t, _voi())
    p = NbvPlanner(GainConfig(max_views=3), FakeReach())
    r = p.initial_view(WOUND, UP)
    model.add_scan(r.next_view.T_base_scanner)
    refused = p.plan(model).next_view  # the station could not move there: nothing scanned
    p.view_refused()
    assert p.views_taken == 1 and len(p.issued) == 2
    taken = []
    while True:
        r = p.plan(model)
        if r.stop.stop:
            break
        assert not too_similar(r.next_view.T_base_scanner, [refused.T_base_scanner], p.config.reachability)
        model.add_scan(r.next_view.T_base_scanner)
        taken.append(r.next_view)
    assert r.stop.reason == "view_budget"
    assert len(model.views) == 3 and len(taken) == 2 and p.views_taken == 3 and len(p.issued) == 4
    with pytest.raises(ValueError, match="no issued view"):
        NbvPlanner(GainConfig(), FakeReach()).view_refused()


def test_flat_skin_seen_once_has_no_hypotheses():
    v, t = heightfield_mesh(lambda X, Y: np.zeros_like(X), half_extent_m=0.06, step_m=0.001)
    model = FakeModel(v, t, Box(WOUND - [0.03, 0.03, 0.01], WOUND + [0.03, 0.03, 0.01]))
    model.add_scan(look_at(WOUND + 0.65 * UP, WOUND))
    r = NbvPlanner(GainConfig(), FakeReach()).plan(model)
    assert r.stop.stop and r.stop.reason == "no_hypotheses" and r.next_view is None


def test_pit_with_the_robot_unable_to_reach_anything_stops_none_reachable(pit):
    v, t, _ = pit
    model = FakeModel(v, t, _voi())
    model.add_scan(look_at(WOUND + 0.65 * UP, WOUND))
    reach = FakeReach(max_polar_deg=-1)
    r = NbvPlanner(GainConfig(), reach).plan(model)
    assert r.stop.reason == "none_reachable" and r.hypotheses and reach.calls > len(r.hypotheses)


# ------------------------------------------------------------------------------------ selection rule

def _h(eye, target=WOUND, score=1.0):
    return ViewHypothesis(look_at(np.asarray(eye, float), target), np.asarray(target, float), "frontier", score=score)


def test_too_similar_needs_both_position_and_axis():
    cfg = ReachabilityConfig()
    prev = [look_at(WOUND + [0, 0, 0.65], WOUND)]
    assert too_similar(look_at(WOUND + [0.02, 0, 0.65], WOUND), prev, cfg)
    assert not too_similar(look_at(WOUND + [0.2, 0, 0.62], WOUND), prev, cfg)  # moved
    # same place, axis turned 30°: a different view
    T = look_at(WOUND + [0, 0, 0.65], WOUND + [0.65 * math.tan(math.radians(30)), 0, 0])
    assert not too_similar(T, prev, cfg)


def test_select_stop_reasons_and_order():
    prev = [look_at(WOUND + [0, 0, 0.65], WOUND)]
    same = _h(WOUND + [0.01, 0, 0.65])
    chk = ReachabilityChecker(FakeReach(), ReachabilityConfig(ring_offsets_rad=()))
    chosen, stop, st = chk.select([same], prev, None)
    assert chosen is None and stop.reason == "all_too_similar" and st.too_similar == 1
    far = _h(WOUND + 0.65 * np.array([math.sin(1.3), 0, math.cos(1.3)]))  # 74° polar: unreachable
    chosen, stop, st = chk.select([same, far], prev, None)
    assert chosen is None and stop.reason == "none_reachable" and st.unreachable == 1
    chosen, stop, _ = chk.select([], prev, None)
    assert stop.reason == "no_hypotheses"
    good = _h(WOUND + 0.65 * np.array([math.sin(0.5), 0, math.cos(0.5)]))
    chosen, stop, st = chk.select([same, far, good], prev, None)
    assert chosen is good and not stop.stop and chosen.q is not None and st.checked == 3


def test_spherical_alternatives_geometry():
    h = _h(WOUND + [0, 0, 0.65])
    cfg = ReachabilityConfig()
    alts = spherical_alternatives(h, cfg)
    radii = (0.65,) + tuple(cfg.extra_standoffs_m)
    assert len(alts) == len(cfg.ring_offsets_rad) * cfg.poses_per_ring * len(radii)
    offs, rs = [], []
    for a in alts:
        eye = a.T_base_scanner[:3, 3]
        r = np.linalg.norm(eye - WOUND)
        rs.append(round(float(r), 9))
        assert np.allclose(a.T_base_scanner[:3, 2], (WOUND - eye) / r)  # looks at the target
        offs.append(math.degrees(math.acos(np.clip((eye - WOUND) @ UP / r, -1, 1))))
    assert np.all(np.diff(offs) >= -1e-9)  # closest first
    assert offs[0] == pytest.approx(10.0) and offs[-1] == pytest.approx(70.0)
    assert sorted(set(rs)) == sorted(radii)
    ring1 = rs[: cfg.poses_per_ring * len(radii)]
    assert ring1[: cfg.poses_per_ring] == [0.65] * cfg.poses_per_ring  # own standoff first in each ring
    only_own = spherical_alternatives(h, ReachabilityConfig(extra_standoffs_m=()))
    assert len(only_own) == len(cfg.ring_offsets_rad) * cfg.poses_per_ring


# ------------------------------------------------------------------------------------ baselines

def test_hemisphere_baseline_has_21_poses_at_0_30_60_degrees():
    views = hemisphere_views(WOUND, UP)
    assert len(views) == 21
    polar = []
    for v in views:
        eye = v.T_base_scanner[:3, 3]
        assert np.linalg.norm(eye - WOUND) == pytest.approx(0.65)
        assert np.allclose(v.T_base_scanner[:3, 2], (WOUND - eye) / 0.65)
        polar.append(round(math.degrees(math.acos((eye - WOUND) @ UP / 0.65))))
    assert polar.count(0) == 1 and polar.count(30) == 8 and polar.count(60) == 12
    reach = FakeReach(max_polar_deg=45)
    ok = reachable_views(views, reach)
    assert len(ok) == 9 and all(v.q is not None for v in ok)


def test_random_baseline_is_reachable_in_the_cap_and_seeded():
    reach = FakeReach(max_polar_deg=40)
    a = random_views(WOUND, UP, 5, reach, np.random.default_rng(7))
    b = random_views(WOUND, UP, 5, FakeReach(max_polar_deg=40), np.random.default_rng(7))
    assert len(a) == 5 and all(v.q is not None for v in a)
    for x, y in zip(a, b):
        assert np.allclose(x.T_base_scanner, y.T_base_scanner)
    for v in a:
        d = (v.T_base_scanner[:3, 3] - WOUND) / 0.65
        assert math.degrees(math.acos(d @ UP)) <= 40 + 1e-9
    assert len(random_views(WOUND, UP, 3, FakeReach(max_polar_deg=-1), np.random.default_rng(0), max_tries=50)) == 0


def test_dense_view_samples_span_the_cap_and_the_standoffs():
    vs = dense_view_samples(WOUND, UP, standoffs_m=(0.5, 0.8), directions=100, max_polar_rad=math.radians(70))
    assert len(vs) == 200
    r = sorted({round(float(np.linalg.norm(v.T_base_scanner[:3, 3] - WOUND)), 6) for v in vs})
    assert r == [0.5, 0.8]
    pol = [math.degrees(math.acos((v.T_base_scanner[:3, 3] - WOUND) @ UP / np.linalg.norm(v.T_base_scanner[:3, 3] - WOUND)))
           for v in vs]
    assert max(pol) <= 70 and min(pol) < 6 and max(pol) > 64


def test_prefilter_skips_the_ik_for_useless_poses_and_accept_vets_reachable_ones():
    reach = FakeReach()
    chk = ReachabilityChecker(reach, ReachabilityConfig(extra_standoffs_m=()))
    top = _h(WOUND + [0, 0, 0.65])

    def off(h):  # angular offset from straight down
        e = h.T_base_scanner[:3, 3] - WOUND
        return math.degrees(math.acos(np.clip(e @ UP / np.linalg.norm(e), -1, 1)))

    # the hypothesis' own pose (and the 10° ring) would only repeat the last look: worth nothing
    chosen, status = chk.resolve(top, [], None, prefilter=lambda h: off(h) > 15)
    assert status == "spherical" and off(chosen) == pytest.approx(20.0) and reach.calls == 1
    # reachable but turned down by accept → the next alternative is tried
    reach.calls = 0
    chosen, status = chk.resolve(_h(WOUND + [0, 0, 0.65]), [], None, accept=lambda h: off(h) > 25)
    assert status == "spherical" and off(chosen) == pytest.approx(30.0)
    assert reach.calls == 1 + 2 * 8 + 1  # itself, the 10° and 20° rings, then the first 30° pose
    # nothing worth asking the IK about
    chosen, status = chk.resolve(_h(WOUND + [0, 0, 0.65]), [], None, prefilter=lambda h: False)
    assert chosen is None and status == "useless"
    # an IK budget ends the search
    tight = ReachabilityChecker(FakeReach(max_polar_deg=-1), ReachabilityConfig(max_ik_calls=5))
    found, stop, st = tight.candidates([_h(WOUND + [0, 0, 0.65]), _h(WOUND + [0.3, 0, 0.5])], [], None)
    assert not found and stop.reason == "none_reachable" and st.ik_calls == 5


# ------------------------------------------------------------------------ reachability memory

def _ring_stream(rng, n_hyps=30):
    """Hypotheses around the wound the way successive iterations propose them: targets a few mm
    apart, viewing directions all over the cap."""
    out = []
    for _ in range(n_hyps):
        t = WOUND + np.r_[rng.uniform(-0.01, 0.01, 2), 0.0]
        pol, az = math.radians(rng.uniform(0, 75)), rng.uniform(0, 2 * math.pi)
        d = np.array([math.sin(pol) * math.cos(az), math.sin(pol) * math.sin(az), math.cos(pol)])
        out.append(_h(t + 0.65 * d, t))
    return out


def test_reachability_memory_skips_the_ik_deep_inside_failed_regions_and_never_loses_a_reachable_pose():
    # reachable: within 35° of straight down and not on the +x side beyond 0.2 m
    hyps = _ring_stream(np.random.default_rng(3))
    audit = ReachabilityChecker(FakeReach(max_polar_deg=35.0, x_max=0.2), ReachabilityConfig(audit_prefilter=True))
    off = ReachabilityChecker(FakeReach(max_polar_deg=35.0, x_max=0.2), ReachabilityConfig(memory_radius_m=0.0))
    stats_on, stats_off = [], []
    for h in hyps:  # every pose of every ring: the checker's whole search, hypothesis by hypothesis
        st = SelectionStats()
        audit.resolve(copy.deepcopy(h), [], None, st, accept=lambda p: False)
        stats_on.append(st)
        st = SelectionStats()
        off.resolve(copy.deepcopy(h), [], None, st, accept=lambda p: False)
        stats_off.append(st)
    rejected = sum(s.prefiltered for s in stats_on)
    assert sum(s.prefilter_wrong for s in stats_on) == 0  # no reachable pose was taken for unreachable
    ik_on, ik_off = sum(s.ik_calls for s in stats_on), sum(s.ik_calls for s in stats_off)
    # the same poses are looked at; a share of them never reaches the IK
    assert rejected > 0 and ik_on + rejected >= ik_off and ik_on < 0.75 * ik_off
    # both choose the same views
    a = ReachabilityChecker(FakeReach(max_polar_deg=35.0, x_max=0.2))
    b = ReachabilityChecker(FakeReach(max_polar_deg=35.0, x_max=0.2), ReachabilityConfig(memory_radius_m=0.0))
    for h in hyps:
        ca, sa = a.resolve(copy.deepcopy(h), [], None)
        cb, sb = b.resolve(copy.deepcopy(h), [], None)
        assert sa == sb and (ca is None) == (cb is None)
        if ca is not None:
            np.testing.assert_allclose(ca.T_base_scanner, cb.T_base_scanner)


def test_reachability_memory_only_trusts_failures_seeded_near_the_current_arm_pose():
    chk = ReachabilityChecker(FakeReach(max_polar_deg=-1), ReachabilityConfig(ring_offsets_rad=()))
    far = [_h(WOUND + [0.3 + 0.005 * i, 0, 0.5]) for i in range(4)]
    q_a, q_b = np.zeros(7), np.full(7, 1.0)
    for h in far[:3]:
        chk.resolve(h, [], q_a)
    st = SelectionStats()
    chk.resolve(far[3], [], q_b, st)  # seeded elsewhere: the IK is asked
    assert st.ik_calls == 1 and st.prefiltered == 0
    st = SelectionStats()
    chosen, status = chk.resolve(_h(WOUND + [0.302, 0, 0.501]), [], q_a + 0.1, st)
    assert chosen is None and status == "unreachable" and st.ik_calls == 0 and st.prefiltered == 1
    chk.forget_unreachable()
    st = SelectionStats()
    chk.resolve(_h(WOUND + [0.302, 0, 0.501]), [], q_a, st)
    assert st.ik_calls == 1


# ------------------------------------------------------------------------ saturation, joint travel

def test_saturation_stop_only_when_enabled_and_the_last_view_added_almost_nothing(pit):
    v, t, _ = pit
    for frac, expect in ((0.0, None), (0.02, "saturated")):
        model = FakeModel(v, t, _voi())
        model.add_scan(look_at(WOUND + 0.65 * UP, WOUND))
        p = NbvPlanner(GainConfig(saturation_growth_fraction=frac), FakeReach())
        first = p.plan(model)
        assert first.next_view is not None
        model.add_scan(first.next_view.T_base_scanner)  # a new look: the model grows
        second = p.plan(model)
        assert second.stop.reason != "saturated" and second.next_view is not None
        model.views.append(copy.copy(model.views[-1]))  # a view that added no point
        model.views[-1].index = len(model.views) - 1
        third = p.plan(model)
        assert (third.stop.reason == "saturated") == (expect == "saturated")


def test_travel_tolerance_takes_the_shortest_move_among_nearly_as_good_candidates():
    def cand(visible, q0):
        h = _h(WOUND + [0, 0, 0.65])
        h.visible, h.score, h.q = visible, 0.8 * visible, np.full(7, q0)
        return h

    best, close_far, close_near, poor = cand(1000, 2.0), cand(950, 1.0), cand(820, 0.1), cand(500, 0.0)
    found = [best, close_far, close_near, poor]
    q = np.zeros(7)
    off = NbvPlanner(GainConfig(travel_gain_tolerance=0.0), FakeReach())
    assert off._shortest_move(found, best, q) is best  # off: the best score, as in the seed
    p = NbvPlanner(GainConfig(travel_gain_tolerance=0.1), FakeReach())
    assert p._shortest_move(found, best, q) is close_far  # 950 ≥ 900, 820 is not
    p = NbvPlanner(GainConfig(travel_gain_tolerance=0.2), FakeReach())
    assert p._shortest_move(found, best, q) is close_near
    assert p._shortest_move(found, best, None) is best  # no arm pose known: nothing to compare


# ------------------------------------------------------------------------------------ step targets

def test_step_targets_find_the_wall_between_a_rim_and_the_floor_below_it():
    # two terraces 1 mm apart on a 1 mm grid: the upper one ends at x = 0, the floor starts at
    # x = 0.5 mm, 3 mm lower (a vertical wall the top view did not sample); normals all up
    xs = np.arange(-0.006, 0.0061, 0.001)
    top = np.array([(x, y, 0.0) for x in xs if x <= 0 for y in xs])
    floor = np.array([(x + 0.0005, y, -0.003) for x in xs if x >= 0 for y in xs])
    p = np.vstack([top, floor])
    st = step_targets(p, np.tile(UP, (len(p), 1)), 0.004, 0.001, math.radians(30), 0.00075, math.radians(80),
                      math.radians(30))
    # the rim row and the rows just behind it (their chords also cross the gap), nothing from the
    # terrace interiors or the floor
    assert len(xs) <= len(st.points) <= 4 * len(xs)
    # every target sits in the gap beside the wall: over the floor's edge, between rim and floor height
    assert np.all((st.points[:, 0] > -0.003) & (st.points[:, 0] < 0.0005))
    assert np.all((st.points[:, 2] < -0.0005) & (st.points[:, 2] > -0.0025))
    # the wall faces +x (into the pit), taken at ≥ 80° (on the rim row the chord is 80.5°: 3 mm over 0.5 mm)
    tilt = np.degrees(np.arccos(st.normals[:, 2]))
    assert np.all((tilt >= 80 - 1e-6) & (tilt <= 90)) and np.allclose(st.normals[:, 1], 0, atol=1e-9)
    assert np.all(st.normals[:, 0] > 0.98)
    rim = np.isclose(st.points[:, 0], 0.00025)
    assert rim.sum() == len(xs)
    slope = math.atan2(0.003, 0.0005)
    assert np.allclose(st.normals[rim], [math.sin(slope), 0, math.cos(slope)], atol=1e-9)
    assert np.allclose(st.weights[rim], math.hypot(0.003, 0.0005) / 0.001)
    # looked at from 30° off the rim's normal, towards the wall's side
    assert np.allclose(st.view_axes, [0.5, 0, math.cos(math.radians(30))], atol=1e-9)
    # the same step with its wall sampled (a view that looked at it): the rim's steepest chord runs
    # down the sampled wall and finds points, so no target is left beside the wall (chords from
    # further back may still cross the rim's corner; the planner drops those as the wall normal
    # they give has been seen head-on by then)
    wall = np.array([(0.00025, y, z) for y in xs for z in (-0.001, -0.002)])
    p2 = np.vstack([top, floor, wall])
    st2 = step_targets(p2, np.tile(UP, (len(p2), 1)), 0.004, 0.001, math.radians(30), 0.00075, math.radians(80),
                       math.radians(30))
    assert not np.any(st2.points[:, 0] > -0.0005)


def test_step_targets_leave_a_smooth_steep_bowl_alone():
    # a spherical bowl 40 mm across with walls up to ~50°, sampled at 1 mm: every chord's midpoint
    # has a sample near it, so no step, although neighbours drop steeply
    xs = np.arange(-0.02, 0.0201, 0.001)
    X, Y = np.meshgrid(xs, xs)
    R = 0.026
    Z = -np.sqrt(np.maximum(R ** 2 - X ** 2 - Y ** 2, 0.0))
    p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    n = -p / np.linalg.norm(p, axis=1, keepdims=True)  # towards the centre: the open side
    st = step_targets(p, n, 0.004, 0.001, math.radians(30), 0.00075, math.radians(80), math.radians(30))
    assert len(st.points) == 0


class SmoothedNormalsModel(FakeModel):
    """A device whose normal window spans a whole low wall: every normal comes out as the skin's."""

    def add_scan(self, T):
        super().add_scan(T)
        self.normals[:] = UP


def _shallow_pit():
    # a punched-out ulcer like vinnie-neuropathic: 7 mm radius, 4 mm deep, walls ≈ 86°
    v, t = heightfield_mesh(pit_z(radius=0.007, depth=0.004, wall=0.0003), half_extent_m=0.025, step_m=0.0002)
    wound = np.hypot(*(v[:, :2] - WOUND[:2]).T) < 0.0075
    return v, t, v[wound]


def test_a_low_steep_wall_under_smoothed_normals_makes_step_views_that_look_into_the_pit():
    v, t, gt = _shallow_pit()
    voi = Box(WOUND - [0.012, 0.012, 0.006], WOUND + [0.012, 0.012, 0.004])
    walls = gt[(gt[:, 2] < WOUND[2] - 0.001) & (gt[:, 2] > WOUND[2] - 0.003)]  # more than 1 mm from rim and floor

    def wall_coverage(m):
        d, _ = cKDTree(m.points).query(walls)
        return float((d < 0.001).mean())

    results = {}
    for radius in (0.0, 0.004):
        model = SmoothedNormalsModel(v, t, voi, width_px=1032)
        model.add_scan(look_at(WOUND + 0.65 * UP, WOUND))
        top = wall_coverage(model)
        planner = NbvPlanner(GainConfig(step_radius_m=radius, max_views=4), FakeReach())
        r = planner.plan(model)
        results[radius] = r
        if radius == 0.0:
            # the seed's targets and the grazing test see nothing left: the walls look done
            assert r.stop.reason == "no_hypotheses" and r.next_view is None
            continue
        assert r.next_view is not None and any(h.kind == "step" for h in r.hypotheses)
        steps = [h for h in r.hypotheses if h.kind == "step"]
        # the step views look obliquely into the pit from every side: about 30° off the skin normal
        polar = [math.degrees(math.acos(-h.T_base_scanner[2, 2])) for h in steps]
        assert len(steps) >= 3 and all(20 < a < 45 for a in polar)
        az = sorted(math.degrees(math.atan2(*(h.T_base_scanner[:3, 3] - WOUND)[[1, 0]])) for h in steps)
        assert max(np.diff(az + [az[0] + 360])) < 180  # around the pit, not all from one side
        covs = [top]
        while r.next_view is not None:
            model.add_scan(r.next_view.T_base_scanner)
            covs.append(wall_coverage(model))
            r = planner.plan(model)
        # the top view skims the walls (this ray caster has no incidence limit; the PhoXi loses them),
        # two step-led views fill them
        assert covs[0] < 0.75 and covs[-1] > 0.93 and len(covs) <= 4


# ------------------------------------------------------------------------------------ DPlane gap targets

def test_open_dplane_cells_are_tested_behind_the_plane_so_a_rim_blocks_oblique_views():
    from woundscan.nbv.hypotheses import DPlane
    from woundscan.nbv.visibility import VisibilityConfig, visible_mask

    # a gap in a horizontal plane at z = 0 (the hidden floor is below it); a rim wall 5 mm high at
    # x = -0.01 .. -0.008 stands beside it, towards the oblique view
    cells = np.array([[x, y, 0.0] for x in np.arange(-0.004, 0.0041, 0.002) for y in np.arange(-0.004, 0.0041, 0.002)])
    dp = DPlane(0, 0, UP.copy(), np.zeros(3), np.zeros(0, np.int64), np.array([0.0, 0.0, 0.65]),
                open_cells=cells)
    weights = {}
    for depth in (0.0, 0.008):
        p = NbvPlanner(GainConfig(gap_depth_m=depth), FakeReach())
        p.dplanes.planes.append(dp)
        P, N, W, O, K = p._targets(np.zeros((0, 3)), np.zeros((0, 3)), (np.zeros((0, 3)), np.zeros((0, 3))),
                                   np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        assert len(P) == len(cells) and (K == 1).all() and (O == 0).all()
        np.testing.assert_allclose(P, cells - [0.0, 0.0, depth])  # pushed along -normal, into the gap
        np.testing.assert_allclose(N, np.tile(UP, (len(cells), 1)))
        weights[depth] = P
    # the skin around the gap (the rim it opens in), sampled at 0.5 mm out to 2 cm
    gx, gy = np.meshgrid(np.arange(-0.02, 0.0201, 0.0005), np.arange(-0.02, 0.0201, 0.0005))
    skin = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    skin = skin[(np.abs(skin[:, 0]) > 0.007) | (np.abs(skin[:, 1]) > 0.007)]
    # 40° off the plane normal from -x: within gap_view_rad (45°) of the normal; a ray from 8 mm below
    # the plane rises through it 6.7 mm towards -x, so the skin (|x| > 7 mm) hides the cells at x < 0
    a = math.radians(40.0)
    T = look_at(np.array([-0.65 * math.sin(a), 0.0, 0.65 * math.cos(a)]), np.zeros(3))
    vis = VisibilityConfig(projector_rule=False)
    n = np.tile(UP, (len(cells), 1))
    on_plane = visible_mask(T, weights[0.0], n, skin, vis)
    behind = visible_mask(T, weights[0.008], n, skin, vis)
    assert on_plane.all()  # the plane itself is air: nothing hides it
    assert not behind[cells[:, 0] < -0.001].any()  # under the skin from this side
    assert behind[cells[:, 0] > 0.001].all()  # seen through the gap
    T_top = look_at(np.array([0.0, 0.0, 0.65]), np.zeros(3))
    assert visible_mask(T_top, weights[0.008], n, skin, vis).all()  # from straight above it is open


def test_open_dplane_cells_count_only_for_views_near_the_plane_normal():
    # an open cell and a frontier point, both facing up; views from 25° and 40° off the normal
    targets = np.zeros((2, 3))
    normals = np.tile(UP, (2, 1))
    kinds = np.array([1, 0], np.int8)

    def view(deg):
        a = math.radians(deg)
        return look_at(np.array([0.65 * math.sin(a), 0.0, 0.65 * math.cos(a)]), np.zeros(3))

    default = NbvPlanner(GainConfig(), FakeReach())._gain_filter(targets, normals, kinds, np.zeros((0, 3)))
    # default gap_view_rad = 30°: the cell counts from 25°, not from 40° (the frontier point from both)
    np.testing.assert_array_equal(default(view(25.0), np.arange(2)), [True, True])
    np.testing.assert_array_equal(default(view(40.0), np.arange(2)), [False, True])
    wide = NbvPlanner(GainConfig(gap_view_rad=math.radians(45.0)), FakeReach())._gain_filter(
        targets, normals, kinds, np.zeros((0, 3)))
    np.testing.assert_array_equal(wide(view(40.0), np.arange(2)), [True, True])


class UnverifiedModel(FakeModel):
    """A reconstruction whose placement the in-scan hand-eye estimate has not confirmed yet."""

    placement_verified = False


def test_an_unverified_placement_keeps_the_scan_going_to_anchor_min_views(pit):
    v, t, gt = pit

    def loop(model, **cfg):
        planner = NbvPlanner(GainConfig(max_views=12, min_gain_fraction=0.4, **cfg), FakeReach())
        r = planner.initial_view(WOUND, UP)
        plans = []
        while r.next_view is not None:
            model.add_scan(r.next_view.T_base_scanner)
            r = planner.plan(model, elapsed_s=0.0)
            plans.append(r)
        return planner, plans

    # demanding 40 % of the model from every view, the planner stops after the first on its own
    _, base = loop(FakeModel(v, t, _voi()))
    n_base = len(base)
    assert n_base < 4 and base[-1].stop.reason in ("no_hypotheses", "none_reachable", "all_too_similar")
    # the same with a verified placement, or with the rule off: the same views
    planner_v, same = loop(FakeModel(v, t, _voi()), anchor_min_views=4)
    planner_off, off = loop(UnverifiedModel(v, t, _voi()), anchor_min_views=0)
    assert len(same) == len(off) == n_base
    # unverified: it goes on to 4 views, each extra one a real, new view, and says why
    planner, plans = loop(UnverifiedModel(v, t, _voi()), anchor_min_views=4)
    assert len(planner.issued) >= 4 and len(plans) >= 4
    assert n_base == 1 and plans[0].stop.reason == "placement_unverified" and not plans[0].stop.stop
    assert all(p.next_view is not None for p in plans[:3])
    T = [h.T_base_scanner for h in planner.issued]
    for i in range(1, len(T)):
        assert not too_similar(T[i], T[:i], planner.config.reachability)
    # the views spread their orientations about two axes, as the hand-eye estimate needs (registration's
    # anchor_min_rotation_deg 8°); the first view's three nearest alternatives would not (6° here)
    R = [h.T_base_scanner[:3, :3] for h in planner.issued[:4]]
    assert rotation_conditioning_deg(R) > 20.0
    nearest = spherical_alternatives(planner.issued[0], planner.config.reachability)[:3]
    assert rotation_conditioning_deg(R[:1] + [h.T_base_scanner[:3, :3] for h in nearest]) < 8.0
    # from the 4th view on the planner's own stop rules apply again
    assert "placement_unverified" not in [p.stop.reason for p in plans[3:]]
    assert plans[-1].stop.stop and plans[-1].stop.reason != "view_budget"


def test_an_unverified_placement_with_nothing_left_to_fill_takes_a_stand_in_of_the_first_view():
    v, t = heightfield_mesh(lambda X, Y: np.zeros_like(X), half_extent_m=0.06, step_m=0.001)
    voi = Box(WOUND - [0.03, 0.03, 0.01], WOUND + [0.03, 0.03, 0.01])
    for model_cls, n, expect_view in ((FakeModel, 2, False), (UnverifiedModel, 0, False), (UnverifiedModel, 2, True)):
        model = model_cls(v, t, voi)
        planner = NbvPlanner(GainConfig(anchor_min_views=n), FakeReach())
        first = planner.initial_view(WOUND, UP).next_view
        model.add_scan(first.T_base_scanner)
        r = planner.plan(model)
        if not expect_view:  # flat skin seen once: nothing to fill (test_flat_skin_seen_once_has_no_hypotheses)
            assert r.stop.reason == "no_hypotheses" and r.next_view is None
            continue
        assert r.next_view is not None and r.stop.reason == "placement_unverified" and not r.stop.stop
        h = r.next_view
        assert h.kind == "spherical" and np.allclose(h.target, first.target)
        assert not too_similar(h.T_base_scanner, [first.T_base_scanner], planner.config.reachability)
        # it still looks at the wound from the best standoff
        assert np.linalg.norm(h.T_base_scanner[:3, 3] - WOUND) == pytest.approx(planner.config.hypotheses.standoff_m,
                                                                                 abs=0.01)


def test_cap_views_join_the_hypotheses_where_the_ik_reaches_them_solved_once(pit):
    v, t, _ = pit
    cfg = GainConfig(max_views=4, cap_directions=30, cap_standoffs_m=(0.55, 0.65), cap_max_polar_rad=math.radians(80.0))
    reach = FakeReach(max_polar_deg=70.0)
    model = FakeModel(v, t, _voi())
    planner = NbvPlanner(cfg, reach)
    model.add_scan(planner.initial_view(WOUND, UP).next_view.T_base_scanner)
    r1 = planner.plan(model)
    caps = [h for h in r1.hypotheses if h.kind == "cap"]
    # the 80° cap at both standoffs, less what the fake IK cannot reach (> 70° off vertical)
    expect = [h for h in dense_view_samples(WOUND, UP, (0.55, 0.65), 30, cfg.cap_max_polar_rad)
              if -h.T_base_scanner[2, 2] >= math.cos(math.radians(70.0))]
    assert 0 < len(caps) == len(expect) < 60
    assert sorted(h.source_id for h in caps) == sorted(h.source_id for h in expect)
    for h in caps:
        assert np.allclose(h.target, WOUND) and -h.T_base_scanner[2, 2] >= math.cos(math.radians(70.0)) - 1e-9
        assert np.linalg.norm(h.T_base_scanner[:3, 3] - WOUND) in (pytest.approx(0.55), pytest.approx(0.65))
    # scored against the pit's open targets like every hypothesis: its steep walls' gaps count only for
    # views within gap_view_rad of their (near-horizontal) planes, i.e. the oblique ones
    seen = [h for h in caps if h.visible > 0]
    assert seen and min(math.degrees(math.acos(-h.T_base_scanner[2, 2])) for h in seen) > 45.0
    solved = planner._cap
    model.add_scan(r1.next_view.T_base_scanner)
    r2 = planner.plan(model)
    assert planner._cap is solved and sum(h.kind == "cap" for h in r2.hypotheses) == len(expect)
    # 0 turns them off, and the seed's Nv mode never gets them
    for c in (GainConfig(max_views=4, cap_directions=0), GainConfig(max_views=4, cap_directions=30, nv_mode="seed")):
        p = NbvPlanner(c, FakeReach(max_polar_deg=40.0))
        m = FakeModel(v, t, _voi())
        m.add_scan(p.initial_view(WOUND, UP).next_view.T_base_scanner)
        assert not any(h.kind == "cap" for h in p.plan(m).hypotheses)


def test_least_travel_prefers_the_shorter_move_among_near_ties():
    """Issue 18.3: of reachable views with (nearly) equal predicted gain, the shortest joint move wins;
    a clearly better view still wins over a shorter move."""
    from woundscan.nbv.planner import least_travel
    from woundscan.nbv.types import ViewHypothesis

    q0 = np.zeros(7)

    def hyp(visible, dq):
        h = ViewHypothesis(np.eye(4), np.zeros(3), "cap", visible=visible)
        h.q = q0 + dq
        return h

    far, near = hyp(1000, np.full(7, 1.0)), hyp(980, np.full(7, 0.1))
    assert least_travel([far, near], q0) is near
    much_better = hyp(1000, np.full(7, 1.0))
    assert least_travel([much_better, hyp(800, np.full(7, 0.1))], q0) is much_better
    assert least_travel([far, near], None) is far
