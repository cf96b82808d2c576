"""Visibility (frustum, range, incidence, projector shadow, occlusion) and the hypothesis score."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.transforms import look_at
from woundscan.nbv.scoring import ScoringConfig, distance_term, hypothesis_score, score_hypotheses
from woundscan.nbv.types import ViewHypothesis
from woundscan.nbv.visibility import (T_SCANNER_PROJECTOR, MeshVisibility, VisibilityConfig, geometric_mask, roll_about_axis,
                            visible_fraction, visible_mask)
from test_nbv_hypotheses import WOUND, heightfield_mesh, step_z

UP = np.array([0.0, 0.0, 1.0])


def grid(half=0.1, step=0.002, z=0.0, center=WOUND):
    xs = np.arange(-half, half + 1e-12, step)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    p = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1) + center
    return p, np.tile(UP, (len(p), 1))


def top_view(height=0.65, target=WOUND):
    return look_at(target + [0, 0, height], target)


# ------------------------------------------------------------------------------------ visibility

def test_projector_is_toed_in_to_cross_the_camera_axis_at_best_standoff():
    T = T_SCANNER_PROJECTOR
    assert T[:3, 3] == pytest.approx([0.35, 0.0, 0.0])
    # the projector ray along its axis passes through (0, 0, 0.65) of the camera frame
    s = np.dot(np.array([0, 0, 0.65]) - T[:3, 3], T[:3, 2])
    assert np.linalg.norm(T[:3, 3] + s * T[:3, 2] - [0, 0, 0.65]) < 1e-12
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_frustum_range_and_incidence():
    cfg = VisibilityConfig()
    T = top_view(0.65)
    p, n = grid(half=0.6, step=0.01)
    m = geometric_mask(T, p, n, cfg)
    # PhoXi M camera view ≈ 0.72 × 0.55 m at 0.65 m; the projector (0.35 m along camera x, toed in,
    # 47.5° wide) lights it from x = −0.36 (the camera's edge) to 0.35 − 0.65·tan(28.3° − 23.75°) ≈ 0.30
    inside = (p[m] - T[:3, 3]) @ T[:3, :3]
    assert -0.38 < inside[:, 0].min() < -0.33 and 0.28 < inside[:, 0].max() < 0.31
    assert 0.25 < np.abs(inside[:, 1]).max() < 0.29
    assert abs(inside[:, 1].mean()) < 0.01
    # range: too near and too far are not measured
    assert geometric_mask(top_view(0.40), WOUND[None], UP[None], cfg)[0] == np.False_
    assert geometric_mask(top_view(1.20), WOUND[None], UP[None], cfg)[0] == np.False_
    assert geometric_mask(top_view(1.00), WOUND[None], UP[None], cfg)[0] == np.True_
    # back-facing and grazing surfaces return nothing
    assert not geometric_mask(T, WOUND[None], -UP[None], cfg)[0]
    grazing = np.array([[math.cos(math.radians(5)), 0, math.sin(math.radians(5))]])
    assert not geometric_mask(T, WOUND[None], grazing, cfg)[0]
    tilted = np.array([[math.sin(math.radians(60)), 0, math.cos(math.radians(60))]])
    assert geometric_mask(T, WOUND[None], tilted, cfg)[0]


def test_projector_shadow_rule():
    # A wall facing the camera side only (normal −x): the camera (at x = 0) sees it at 50°,
    # the projector (0.35 m to +x) is behind it.
    T = top_view(0.65)  # scanner x axis = base −y? check via the pose itself
    proj = (T @ T_SCANNER_PROJECTOR)[:3, 3]
    away = proj - T[:3, 3]
    away[2] = 0
    away /= np.linalg.norm(away)
    n = math.cos(math.radians(50)) * UP - math.sin(math.radians(50)) * away  # tilted away from the projector
    p = WOUND - 0.1 * away
    cam_only = geometric_mask(T, p[None], n[None], VisibilityConfig(projector_rule=False))[0]
    both = geometric_mask(T, p[None], n[None], VisibilityConfig(projector_rule=True))[0]
    assert cam_only and not both


def test_zbuffer_occlusion_hides_points_under_an_overhang():
    p, n = grid(half=0.1, step=0.002)
    lid, _ = grid(half=0.02, step=0.001, z=0.05)  # a 4 cm lid 5 cm above the skin
    T = top_view(0.65)
    vis = visible_mask(T, p, n, np.vstack([p, lid]), VisibilityConfig(projector_rule=False))
    r = np.abs(p - WOUND)[:, :2].max(axis=1)
    assert not vis[r < 0.015].any()  # straight under the lid
    assert vis[r > 0.04].all()  # far from the lid's shadow
    # without occluders everything in the frustum is visible
    assert visible_mask(T, p, n, None, VisibilityConfig(projector_rule=False)).all()


def test_zbuffer_agrees_with_exact_ray_casting_on_a_step():
    v, t = heightfield_mesh(step_z(0.02), half_extent_m=0.06, step_m=0.001)
    rng = np.random.default_rng(1)
    pts = v[rng.choice(len(v), 6000, replace=False)]
    z = pts[:, 2] - WOUND[2]
    flat = (np.abs(z) < 1e-9) | (np.abs(z - 0.02) < 1e-9)
    pts = pts[flat]
    nrm = np.tile(UP, (len(pts), 1))
    mesh = MeshVisibility(v, t, VisibilityConfig())
    agree = []
    for pol, az in ((0, 0), (35, 180), (35, 0), (50, 90), (45, 200)):
        th, ph = math.radians(pol), math.radians(az)
        T = look_at(WOUND + 0.65 * np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph),
                                             math.cos(th)]), WOUND)
        exact = mesh.visible(T, pts, nrm)
        zb = visible_mask(T, pts, nrm, v, VisibilityConfig())
        agree.append((exact == zb).mean())
        if pol == 35 and az == 180:  # seen from the high side: the floor next to the step is in shadow
            shadow = (pts[:, 0] - WOUND[0] > 0.001) & (pts[:, 0] - WOUND[0] < 0.010) & (np.abs(pts[:, 1] - WOUND[1]) < 0.03)
            assert shadow.sum() > 20
            assert not exact[shadow].any()
            assert zb[shadow].mean() < 0.1
    assert min(agree) > 0.975, agree


# ------------------------------------------------------------------------------------ scoring

def test_distance_terms():
    assert distance_term(0.0) == 1.0
    assert distance_term(0.5) == pytest.approx(math.exp(-1))
    assert distance_term(0.5, ScoringConfig(distance_term="gaussian")) == pytest.approx(math.exp(-1))
    assert distance_term(0.5, ScoringConfig(distance_term="exp_growth")) == pytest.approx(math.e)
    assert hypothesis_score(100, 50, 0.0) == pytest.approx(0.8 * 100 + 100 + 0.2 * 50)


def _hyp(eye, target, size=0):
    return ViewHypothesis(look_at(eye, target), np.asarray(target, float), "frontier", size=size)


def test_scoring_ranks_the_view_of_the_uncovered_region_first():
    # covered skin everywhere; the uncovered region's rim (frontier points) is 15 cm to +x, inside a
    # "pocket" with a wall on its −x side that blocks views from −x.
    skin, skin_n = grid(half=0.25, step=0.003)
    hole_c = WOUND + [0.15, 0.0, 0.0]
    ang = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    rim = hole_c + np.stack([0.02 * np.cos(ang), 0.02 * np.sin(ang), np.zeros_like(ang)], 1)
    rim_n = np.tile(UP, (len(rim), 1))
    wy, wz = np.meshgrid(np.arange(-0.06, 0.06, 0.002), np.arange(0.0, 0.12, 0.002))
    wall = np.stack([np.full(wy.size, hole_c[0] - 0.04), wy.ravel() + hole_c[1], wz.ravel() + hole_c[2]], 1)
    occ = np.vstack([skin, rim, wall])
    sees_hole = _hyp(hole_c + [0.15, 0, 0.63], hole_c)  # from +x, above the hole
    blocked = _hyp(hole_c + [-0.45, 0, 0.45], hole_c)  # from −x, behind the wall
    covered = _hyp(WOUND + [-0.45, 0, 0.0] + [0, 0, 0.65], WOUND + [-0.45, 0, 0.0])  # looks at covered skin
    ranked = score_hypotheses([covered, blocked, sees_hole], rim, rim_n, occ, previous_position=None,
                              config=ScoringConfig(projector_roll_samples=0))
    assert ranked[0] is sees_hole
    assert sees_hole.visible == 300
    assert blocked.visible < 30  # the wall hides the rim
    assert covered.visible == 0
    assert ranked[0].score > ranked[1].score > 0


def test_distance_term_breaks_ties_towards_the_nearer_view():
    p, n = grid(half=0.02, step=0.002)
    prev = WOUND + [0.0, 0.0, 0.65]
    near = _hyp(WOUND + 0.65 * np.array([math.sin(0.3), 0, math.cos(0.3)]), WOUND)
    far = _hyp(WOUND + 0.65 * np.array([-math.sin(0.9), 0, math.cos(0.9)]), WOUND)
    ranked = score_hypotheses([far, near], p, n, None, prev, ScoringConfig(projector_roll_samples=0))
    assert near.visible == far.visible == len(p)
    assert ranked[0] is near
    grow = score_hypotheses([far, near], p, n, None, prev,
                            ScoringConfig(distance_term="exp_growth", projector_roll_samples=0))
    assert grow[0] is far


def test_nh_contributes_with_gamma():
    p, n = grid(half=0.02, step=0.002)
    a, b = _hyp(WOUND + [0, 0, 0.65], WOUND, size=10), _hyp(WOUND + [0.001, 0, 0.65], WOUND, size=500)
    ranked = score_hypotheses([a, b], p, n, None, None)
    assert ranked[0] is b and b.score - a.score == pytest.approx(0.2 * 490)


def test_target_subsampling_scales_nv_back():
    p, n = grid(half=0.05, step=0.001)
    h = _hyp(WOUND + [0, 0, 0.65], WOUND)
    score_hypotheses([h], p, n, None, None, ScoringConfig(max_target_points=1000))
    assert h.visible == pytest.approx(len(p), rel=0.01)



def test_gain_filter_is_asked_about_visible_targets_only_and_the_subsample_is_fixed():
    from woundscan.nbv.scoring import target_subsample

    p, n = grid(half=0.6, step=0.004)  # most of it outside the frustum of a view of the centre
    h = _hyp(WOUND + [0, 0, 0.65], WOUND)
    cfg = ScoringConfig(projector_roll_samples=0, max_target_points=5000)
    sel = target_subsample(len(p), 5000, 0)
    assert np.array_equal(sel, np.sort(np.random.default_rng(0).choice(len(p), 5000, replace=False)))
    assert target_subsample(len(p), 5000, 0) is sel and not sel.flags.writeable  # drawn once
    seen = visible_mask(h.T_base_scanner, p[sel], n[sel])
    assert 0 < seen.sum() < 0.5 * len(sel)
    asked = []

    def even_only(T, idx):
        asked.append(np.array(idx))
        return idx % 2 == 0

    score_hypotheses([h], p, n, None, None, cfg, gain_filter=even_only)
    idx = np.concatenate(asked)
    assert np.array_equal(np.sort(idx), sel[seen])  # exactly the visible targets, by index into ``p``
    expect = (seen & (sel % 2 == 0)).sum() * len(p) / len(sel)
    assert h.visible == round(expect)

def test_projector_field_of_view_is_the_documented_projection_angle_and_its_zbuffer_too():
    # Photoneo: 47.5° x 36.0° projection angle, narrower than the camera's 58° x 45°; the lit patch
    # (not the camera image) bounds what a view measures
    T = top_view(0.65)
    p, n = grid(half=0.45, step=0.005)
    cam_only = geometric_mask(T, p, n, VisibilityConfig(projector_rule=False))
    lit = geometric_mask(T, p, n, VisibilityConfig())
    wider = geometric_mask(T, p, n, VisibilityConfig(projector_fov_deg=(58.0, 45.0)))
    assert not (lit & ~cam_only).any() and not (lit & ~wider).any()
    assert (cam_only & ~lit).sum() > 100
    # the lit patch on flat skin at 0.65 m: the projector sits 0.35 m along x, toed in; its extent in y
    # at the crossing distance is 2·d·tan(18°) with d the projector-to-crossing distance
    # along the camera's vertical through the image centre
    d = math.hypot(0.35, 0.65)
    pc = (p - T[:3, 3]) @ T[:3, :3]  # points in the camera frame
    col = lit & (np.abs(pc[:, 0]) < 0.003)
    ys = pc[col, 1]
    assert abs((ys.max() - ys.min()) - 2 * d * math.tan(math.radians(18.0))) < 0.012
    # the occlusion test must not reject what the projector lights (flat skin: no occluder)
    vis = visible_mask(T, p, n, p, VisibilityConfig())
    assert (vis == lit).mean() > 0.995


def test_expected_visibility_averages_the_projector_over_the_unknown_roll():
    # skin with a 4 cm tall wall 1.5 cm beside a test spot: the wall shadows the spot from a projector
    # on its side, not from one on the other side
    skin, skin_n = grid(half=0.08, step=0.001)
    wy, wz = np.meshgrid(np.arange(-0.08, 0.08, 0.001), np.arange(0.0, 0.04, 0.001))
    wall = np.stack([np.full(wy.size, WOUND[0] + 0.015), wy.ravel() + WOUND[1], wz.ravel() + WOUND[2]], 1)
    occ = np.vstack([skin, wall])
    spot = WOUND[None] + [[0.0, 0.0, 0.0]]
    T = look_at(WOUND + [0, 0, 0.65], WOUND)
    cfg = VisibilityConfig()
    lit = [bool(visible_mask(roll_about_axis(T, r), spot, UP[None], occ, cfg)[0])
           for r in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    assert any(lit) and not all(lit)  # the roll decides
    f = visible_fraction(T, spot, UP[None], occ, cfg, roll_samples=8)[0]
    assert f == pytest.approx(np.mean(lit))
    # the camera alone sees it from every roll
    assert visible_fraction(T, spot, UP[None], occ, VisibilityConfig(projector_rule=False))[0] == 1.0


def test_only_the_most_promising_hypotheses_get_the_occlusion_test():
    skin, _ = grid(half=0.25, step=0.003)
    hole_c = WOUND + [0.15, 0.0, 0.0]
    ang = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    rim = hole_c + np.stack([0.02 * np.cos(ang), 0.02 * np.sin(ang), np.zeros_like(ang)], 1)
    rim_n = np.tile(UP, (len(rim), 1))
    wy, wz = np.meshgrid(np.arange(-0.06, 0.06, 0.002), np.arange(0.0, 0.12, 0.002))
    wall = np.stack([np.full(wy.size, hole_c[0] - 0.04), wy.ravel() + hole_c[1], wz.ravel() + hole_c[2]], 1)
    occ = np.vstack([skin, rim, wall])

    def hyps():
        return [_hyp(WOUND + [-0.45, 0, 0.65], WOUND + [-0.45, 0, 0.0]),  # covered skin: bound 0
                _hyp(hole_c + [-0.45, 0, 0.45], hole_c),  # behind the wall: bound 300, really < 30
                _hyp(hole_c + [0.15, 0, 0.63], hole_c)]  # sees the rim: 300
    cfg = ScoringConfig(projector_roll_samples=0, max_exact_hypotheses=2)
    ranked = score_hypotheses(hyps(), rim, rim_n, occ, None, cfg)
    full = score_hypotheses(hyps(), rim, rim_n, occ, None, ScoringConfig(projector_roll_samples=0,
                                                                          max_exact_hypotheses=0))
    assert [h.visible for h in ranked[:2]] == [h.visible for h in full[:2]]  # the two with a bound were tested
    assert ranked[0].visible == 300 and ranked[1].visible < 30
    assert ranked[2].visible == 0  # kept its (exact-anyway) bound, ranked after the tested ones
