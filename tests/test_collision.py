"""Collision model (coal through Pinocchio), standoff queries and view reachability."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.drivers.kinova.collision import (SCANNER_BAR_CENTRE_IN_SCANNER_M, CollisionConfig, CollisionModel, Obstacle,
                                      ViewIK, ViewIKConfig, bench_obstacles)
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.core.transforms import apply, look_at, make_T

HOME = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])  # Kinova's factory "Home"
RETRACT = np.radians([0.0, -20.0, 180.0, -146.0, 0.0, -50.0, 90.0])
FOLDED = np.array([0.0, 0.0, 0.0, 2.55, 0.0, 2.05, 0.0])  # elbow and wrist folded back onto the upper arm
WOUND = np.array([0.45, 0.0, -0.15])  # bench geometry: skin 0.15 m above the mattress top


@pytest.fixture(scope="module")
def bench(kin) -> CollisionModel:
    return CollisionModel(kin, bench_obstacles())


def _skin_patch(centre, radius=0.12, spacing=0.004) -> np.ndarray:
    g = np.arange(-radius, radius + 1e-9, spacing)
    X, Y = np.meshgrid(g, g)
    m = X ** 2 + Y ** 2 <= radius ** 2
    return np.column_stack([centre[0] + X[m], centre[1] + Y[m], np.full(m.sum(), centre[2])])


def test_pair_list_excludes_adjacent_links(bench):
    pairs = set(bench.pair_names)
    chain = ["base_link", "shoulder_link", "half_arm_1_link", "half_arm_2_link", "forearm_link",
             "spherical_wrist_1_link", "spherical_wrist_2_link", "bracelet_link"]
    for a, b in zip(chain, chain[1:]):
        assert (a, b) not in pairs and (b, a) not in pairs
    assert ("half_arm_1_link", "forearm_link") in pairs
    assert ("forearm_link", "scanner_body") in pairs
    assert ("bracelet_link", "scanner_body") not in pairs  # rigidly bolted together
    assert ("scanner_body", "mattress") in pairs
    assert not any("base_link" in p and "mattress" in p for p in pairs)  # the base is bolted to the pedestal


def test_zero_home_and_retract_are_free_folded_collides(bench):
    for q in (np.zeros(7), HOME, RETRACT):
        rep = bench.check(q)
        assert not rep.in_collision, rep.pairs
        assert not bench.in_collision(q)
    rep = bench.check(FOLDED)
    assert rep.in_collision and bench.in_collision(FOLDED)
    assert ("half_arm_1_link", "bracelet_link") in rep.pairs
    assert all(b not in ("mattress", "pedestal", "floor") for _, b in rep.pairs)  # purely self-collision


def test_single_bending_joint_sweeps_do_not_self_collide(kin):
    # each elbow/wrist alone, anywhere in its range, is mechanically possible on the real arm
    cm = CollisionModel(kin, [])
    for j in (1, 3, 5):
        for v in np.linspace(kin.limits.lower_rad[j], kin.limits.upper_rad[j], 15):
            q = np.zeros(7)
            q[j] = v
            assert not cm.in_collision(q), (j, v, cm.check(q).pairs)


def test_arm_reaching_into_the_mattress_collides(bench):
    q = np.zeros(7)
    q[1] = math.radians(125.0)  # shoulder tipped forward over the bed: the wrist ends below the mattress top
    rep = bench.check(q)
    assert rep.in_collision
    assert any(b == "mattress" for _, b in rep.pairs)


def test_distance_to_a_sphere_in_front_of_the_scanner(kin):
    q = HOME
    T_s = kin.fk_frame(q, "scanner")
    # bar front face is the optical frame's z = 0 plane; put a sphere 0.20 m ahead of the bar's centre
    front_centre = apply(T_s, (SCANNER_BAR_CENTRE_IN_SCANNER_M[0], 0.0, 0.0))
    centre = front_centre + 0.20 * T_s[:3, 2]
    ball = Obstacle("ball", "sphere", (0.05,), make_T(None, centre))
    cm = CollisionModel(kin, [ball])
    c = cm.min_distance_to_env(q)
    assert c.obstacle == "ball" and c.robot == "scanner_body"
    assert c.distance_m == pytest.approx(0.15, abs=1e-6)
    assert not cm.in_collision(q)


def test_margin_makes_near_contact_a_collision(kin):
    q = HOME
    T_s = kin.fk_frame(q, "scanner")
    centre = apply(T_s, (SCANNER_BAR_CENTRE_IN_SCANNER_M[0], 0.0, 0.0)) + 0.055 * T_s[:3, 2]
    ball = [Obstacle("ball", "sphere", (0.05,), make_T(None, centre))]  # 5 mm from the bar
    assert CollisionModel(kin, ball, CollisionConfig(env_margin_m=0.01)).in_collision(q)
    assert not CollisionModel(kin, ball, CollisionConfig(env_margin_m=0.0)).in_collision(q)


def test_scanned_cloud_octree_collides_only_where_it_is(kin):
    q = HOME
    cm = CollisionModel(kin, [], CollisionConfig(env_margin_m=0.0))
    T_s = kin.fk_frame(q, "scanner")
    centre = apply(T_s @ make_T(None, SCANNER_BAR_CENTRE_IN_SCANNER_M), (0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    blob = centre + rng.uniform(-0.03, 0.03, (2000, 3))
    cm.set_cloud(blob, 0.01)
    rep = cm.check(q)
    assert rep.in_collision and ("scanner_body", "cloud") in rep.pairs
    cm.set_cloud(blob + np.array([0.0, 0.0, -0.8]) + (0.6, 0.6, 0.0), 0.01)  # same cloud, far away
    assert not cm.in_collision(q)
    cm.set_cloud(blob, 0.01)
    cm.clear_cloud()
    assert not cm.in_collision(q)


def test_scanner_standoff_to_skin(kin):
    q = HOME
    cm = CollisionModel(kin, [])
    T_s = kin.fk_frame(q, "scanner")
    # a skin patch facing the scanner 0.45 m ahead of the lens, wider than the bar
    g = np.linspace(-0.3, 0.3, 61)
    U, V = np.meshgrid(g, g)
    local = np.column_stack([U.ravel() + 0.175, V.ravel(), np.full(U.size, 0.45)])
    cm.set_skin_points(apply(T_s, local))
    sd = cm.scanner_standoff_m(q)
    assert sd == pytest.approx(0.45, abs=1e-9)  # exact box-to-point distance
    assert cm.scanner_standoff_m(q, limit_m=0.40) == math.inf  # farther than the limit
    assert cm.scanner_standoff_m(q, limit_m=0.50) == pytest.approx(0.45, abs=1e-9)
    # a point beside the bar's far end: distance to the box corner region, not to the lens
    side = apply(T_s, (0.175 + 0.21 + 0.3, 0.0, -0.035))
    cm.set_skin_points(side[None])
    assert cm.scanner_standoff_m(q) == pytest.approx(0.3, abs=1e-9)
    assert cm.scanner_standoff_m(q, limit_m=0.35) == pytest.approx(0.3, abs=1e-9)
    cm.set_skin_points(None)
    assert cm.scanner_standoff_m(q) == math.inf


def test_obstacle_signed_distance():
    box = Obstacle.box_from_bounds("b", (0, 0, 0), (1, 2, 3))
    np.testing.assert_allclose(box.signed_distance([[0.5, 1, 4], [0.5, 1, 1.5], [2, 1, 1.5]]), [1.0, -0.5, 1.0])
    cyl = Obstacle("c", "cylinder", (0.5, 2.0), make_T(None, (0, 0, 1)))
    np.testing.assert_allclose(cyl.signed_distance([[1.5, 0, 1], [0, 0, 3], [0, 0, 1]]), [1.0, 1.0, -0.5])
    with pytest.raises(ValueError, match="positive"):
        Obstacle("x", "box", (1, -1, 1))


def test_tool_change_rebuilds_the_scanner_geometry():
    k = Gen3Kinematics()
    q = HOME
    T_s = k.fk_frame(q, "scanner")
    # inside the bar near one end, away from the mount
    centre = apply(T_s @ make_T(None, SCANNER_BAR_CENTRE_IN_SCANNER_M), (0.15, 0.0, 0.0))
    ball = [Obstacle("ball", "sphere", (0.02,), make_T(None, centre))]
    cm = CollisionModel(k, ball, CollisionConfig(env_margin_m=0.0))
    assert cm.in_collision(q)
    k.T_flange_scanner = make_T(None, (-0.175, 0.0, 0.30))  # a longer mount moves the bar 0.2 m out
    assert not cm.in_collision(q)
    c = cm.min_distance_to_env(q)  # now the mount passes the ball: 0.15 − 0.04 half-width − 0.02 radius
    assert c.robot == "scanner_mount" and c.distance_m == pytest.approx(0.09, abs=1e-6)


# ---------------------------------------------------------------------- view reachability
@pytest.fixture(scope="module")
def view_ik() -> ViewIK:
    k = Gen3Kinematics()
    return ViewIK(k, CollisionModel(k, bench_obstacles()), ViewIKConfig(min_standoff_m=0.40),
                  skin_points=_skin_patch(WOUND))


def test_straight_down_view_over_the_wound_is_reachable(view_ik):
    T = look_at(WOUND + (0.0, 0.0, 0.58), WOUND)
    q = view_ik.solve(T, HOME)
    assert q is not None
    T_got = view_ik.kin.fk_frame(q, "scanner")
    assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) <= 1e-3
    assert math.acos(min(1.0, float(T_got[:3, 2] @ T[:3, 2]))) <= math.radians(0.5)
    assert view_ik.kin.limits.contains(q)
    assert not view_ik.collision.in_collision(q)
    assert view_ik.collision.scanner_standoff_m(q) >= 0.40


def test_target_inside_the_bed_is_unreachable(view_ik):
    T = look_at(np.array([0.9, 0.6, -0.40]), np.array([0.9, 0.6, -1.0]))
    sol = view_ik.solve_detailed(T, HOME)
    assert sol.q is None and "mattress" in sol.reason
    # just above the mattress, sideways: IK exists but the bar would lie in the mattress
    no_skin = ViewIK(view_ik.kin, CollisionModel(view_ik.kin, bench_obstacles()))
    T = look_at(np.array([0.6, 0.3, -0.27]), np.array([0.6, 1.0, -0.27]))
    assert view_ik.kin.solve_view(T, HOME).success
    sol = no_skin.solve_detailed(T, HOME)
    assert sol.q is None and "collision" in sol.reason


def test_scanner_too_close_to_skin_is_unreachable(view_ik):
    T = look_at(WOUND + (0.0, 0.0, 0.30), WOUND)
    sol = view_ik.solve_detailed(T, HOME)
    assert sol.q is None and "skin" in sol.reason
    # 0.45 m straight above: fine for a 0.40 m rule, not for 0.46 m (the rule judges the scanner body)
    lenient = ViewIK(view_ik.kin, view_ik.collision, ViewIKConfig(min_standoff_m=0.40))
    T = look_at(WOUND + (0.0, 0.0, 0.45), WOUND)
    q = lenient.solve(T, HOME)
    assert q is not None
    assert lenient.collision.scanner_standoff_m(q) >= 0.40
    strict = ViewIK(view_ik.kin, view_ik.collision, ViewIKConfig(min_standoff_m=0.46))
    assert strict.acceptable(q).startswith("scanner")


def test_far_target_fails_fast(view_ik):
    sol = view_ik.solve_detailed(look_at(np.array([1.6, 0.0, 0.2]), np.array([2.0, 0.0, 0.0])), HOME)
    assert sol.q is None and sol.ik is not None and sol.ik.iterations == 0


def test_solve_many_matches_single_queries(view_ik):
    rng = np.random.default_rng(5)
    Ts = []
    for _ in range(12):
        th, ph, r = math.radians(rng.uniform(0, 40)), rng.uniform(0, 2 * math.pi), rng.uniform(0.5, 0.62)
        d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        Ts.append(look_at(WOUND + r * d, WOUND))
    out = view_ik.solve_many(Ts, HOME)
    assert len(out) == 12 and sum(q is not None for q in out) >= 6
    for T, q in zip(Ts, out):
        if q is None:
            continue
        T_got = view_ik.kin.fk_frame(q, "scanner")
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) <= 1e-3
        assert view_ik.acceptable(q) == ""


def test_view_ik_satisfies_the_planner_protocol(view_ik):
    from woundscan.nbv.types import ViewReachability

    def use(r: ViewReachability, T):
        return r.solve(T, None)

    q = use(view_ik, look_at(WOUND + (0.05, 0.0, 0.58), WOUND))
    assert q is None or q.shape == (7,)
