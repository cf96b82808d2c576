"""The trajectory gate: each rule refuses what breaks it (naming rule, time and values), valid moves
are issued, and bypassing the gate is structurally hard (hand-made, mutated, replayed, revoked)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.config import validate
from woundscan.core.errors import ConfigError, DeviceDisconnected
from woundscan.drivers.kinova.client import ArmClient
from woundscan.drivers.kinova.collision import CollisionModel, bench_obstacles
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.motion import MotionLimitsConfig, MotionProfile, plan_ptp, scale_to
from woundscan.core.trajectory import GateBypassError, JointTrajectory
from woundscan.safety.gate import GateContext, GateRejection, TrajectoryGate
from woundscan.safety.limits import SafetyConfig

DEG = math.pi / 180
HOME = np.array([0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2])
# the former default profile (half the hardware joint speeds): slow enough for the patient zone here
LIMITS = MotionLimitsConfig(velocity_rad_s=list(gen3_urdf.VELOCITY_LIMITS_RAD_S), speed_scale=0.5)
# the scanner 0.60 m above the bench wound (0.45, 0, -0.15) looking straight down
VIEW = np.array([-0.197, 0.098, 2.953, -1.432, 0.018, -1.614, 1.951])
# folded wrist: the scanner bar against the upper arm (found with the collision model)
FOLDED = np.array([0.0, 0.767, 3.142, -2.175, 0.0, -1.957, 1.571])


@pytest.fixture(scope="module")
def view_q(kin):
    r = kin.solve_view((np.array([0.45, 0.0, 0.45]), np.array([0.0, 0.0, -1.0])), HOME)
    assert r.success
    return r.q


def skin_patch(z=-0.15, cx=0.45, cy=0.0, half=0.15, n=31) -> np.ndarray:
    """A gently curved skin surface around the bench wound (base frame)."""
    u, v = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    return np.column_stack([cx + u.ravel(), cy + v.ravel(), z - 0.3 * (u.ravel() ** 2)])


def _reject(gate, traj, measured=None, ctx=None) -> GateRejection:
    with pytest.raises(GateRejection) as e:
        gate.check(traj, traj.q[0] if measured is None else measured, ctx)
    err = e.value
    assert 0.0 <= err.sample_time_s <= traj.duration_s + 1e-9
    assert err.rule in str(err) and f"t={err.sample_time_s:.3f}" in str(err)
    return err


def _copy(traj, **kw) -> JointTrajectory:
    d = {k: np.array(getattr(traj, k)) for k in ("t_s", "q", "qd", "qdd")}
    d.update(kw)
    return JointTrajectory(**d)


# ---------------------------------------------------------------- kinematics used by the gate
def test_batch_kinematics_matches_pinocchio(kin, gate):
    Q = np.random.default_rng(0).uniform(kin.limits.lower_rad, kin.limits.upper_rad, (40, 7))
    R, p = gate._batch.frames(Q)
    names = ["shoulder_link", "half_arm_1_link", "half_arm_2_link", "forearm_link", "spherical_wrist_1_link",
             "spherical_wrist_2_link", "bracelet_link", "flange"]
    for i in range(len(Q)):
        poses = kin.link_poses(Q[i])
        for f, name in enumerate(names):
            np.testing.assert_allclose(R[i, f], poses[name][:3, :3], atol=1e-12)
            np.testing.assert_allclose(p[i, f], poses[name][:3, 3], atol=1e-12)


def test_covering_spheres_contain_the_collision_shapes(kin, gate):
    """Every point of the scanner box and of the link cylinders lies inside some gate sphere."""
    rng = np.random.default_rng(1)
    body = gate.config.zones.scanner_body
    c, h = np.asarray(body.center_m), np.asarray(body.size_m) / 2
    pts_s = c + rng.uniform(-1, 1, (4000, 3)) * h  # scanner frame
    T_fs = kin.T_flange_scanner
    pts_f = pts_s @ T_fs[:3, :3].T + T_fs[:3, 3]
    cen = gate._sph_local[gate._sph_scanner]
    rad = gate._sph_radius[gate._sph_scanner]
    d = np.linalg.norm(pts_f[:, None, :] - cen[None], axis=2) - rad
    assert np.all(d.min(axis=1) <= 1e-12)
    # every URDF collision primitive of the moving links (cylinders, the vision-module box)
    import xml.etree.ElementTree as ET

    from woundscan.drivers.kinova import gen3_urdf
    from woundscan.core.transforms import from_xyz_rpy

    checked = 0
    for link in ET.fromstring(kin.urdf_text).findall("link"):
        name = link.get("name")
        if name == "base_link" or name not in gen3_urdf.LINKS:
            continue
        fi = gen3_urdf.LINKS.index(name) - 1
        cols = np.flatnonzero(gate._sph_frame == fi)
        for col in link.findall("collision"):
            o = col.find("origin")
            T = from_xyz_rpy([float(v) for v in o.get("xyz").split()], [float(v) for v in o.get("rpy").split()])
            g = col.find("geometry")
            if g.find("cylinder") is not None:
                r, L = float(g.find("cylinder").get("radius")), float(g.find("cylinder").get("length"))
                ang, rad = rng.uniform(0, 2 * np.pi, 3000), r * np.sqrt(rng.uniform(0, 1, 3000))
                rad[:1000] = r  # plenty on the mantle and the rims
                pts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-L / 2, L / 2, 3000)])
                pts[:200, 2] = np.sign(pts[:200, 2]) * L / 2
            else:
                size = np.array([float(v) for v in g.find("box").get("size").split()])
                pts = rng.uniform(-1, 1, (3000, 3)) * size / 2
                pts[:300] = np.sign(pts[:300]) * size / 2  # the corners
            pts = pts @ T[:3, :3].T + T[:3, 3]
            d = np.linalg.norm(pts[:, None, :] - gate._sph_local[cols][None], axis=2) - gate._sph_radius[cols]
            assert np.all(d.min(axis=1) <= 1e-12), name
            checked += 1
    assert checked == 8  # seven link cylinders and the vision module


# ---------------------------------------------------------------- issuing and the seal
async def test_a_valid_move_is_issued_and_arm_client_refuses_everything_else(gate, view_q):
    traj = plan_ptp(HOME, view_q, LIMITS)
    issued = gate.check(traj, HOME, GateContext(skin_patch(), label="initial view"))
    assert issued is traj
    client = ArmClient("unix:/nonexistent/woundscan-arm.sock", gate)  # never connected: verify runs before any I/O
    forged = plan_ptp(HOME, view_q + 0.01, LIMITS)
    with pytest.raises(GateBypassError, match="not issued"):
        await client.execute(forged)
    mutated = _copy(traj, q=np.array(traj.q) + np.where(np.arange(len(traj.t_s))[:, None] == 100, 1e-9, 0.0))
    with pytest.raises(GateBypassError):
        await client.execute(mutated)
    # identical samples are the same trajectory: the seal is the content, and it opens once; this
    # client has no server, so getting past the seal ends in DeviceDisconnected
    with pytest.raises(DeviceDisconnected):
        await client.execute(_copy(traj))
    with pytest.raises(GateBypassError, match="already executed"):  # a replay
        await client.execute(traj)


def test_editing_an_issued_trajectory_in_place_breaks_the_seal(gate, view_q):
    traj = gate.check(plan_ptp(HOME, view_q, LIMITS), HOME)
    traj.q.setflags(write=True)  # numpy lets the owner of the buffer do this
    traj.q[500, 1] += 0.3
    with pytest.raises(GateBypassError):
        gate.verify(traj)


def test_nan_smuggled_into_a_trajectory_is_refused(gate, view_q):
    traj = plan_ptp(HOME, view_q, LIMITS)
    traj.qd.setflags(write=True)
    traj.qd[10, 3] = np.nan
    err = _reject(gate, traj)
    assert err.rule == "structure" and err.values["finite"] is False
    with pytest.raises(ValueError, match="NaN"):
        JointTrajectory(np.array([0.0, 0.01]), np.full((2, 7), np.nan), np.zeros((2, 7)), np.zeros((2, 7)))


def test_stop_revokes_and_stale_issues_expire(kin, view_q):
    cfg = SafetyConfig.model_validate({"gate": {"issue_ttl_s": 0.05}})
    g = TrajectoryGate(cfg, kin, CollisionModel(kin, bench_obstacles()))
    a = g.check(plan_ptp(HOME, view_q, LIMITS), HOME)
    assert g.issued_count == 1 and g.revoke_all() == 1
    with pytest.raises(GateBypassError):
        g.verify(a)
    b = g.check(plan_ptp(HOME, view_q, LIMITS, dt=0.002), HOME)
    import time

    time.sleep(0.06)
    with pytest.raises(GateBypassError, match="older than"):
        g.verify(b)


# ---------------------------------------------------------------- one test per rule
def test_start_must_equal_the_measured_pose(gate, view_q):
    traj = plan_ptp(HOME, view_q, LIMITS)
    measured = HOME + np.array([0, 0, 0, 0, 0, 0.6 * DEG, 0])
    err = _reject(gate, traj, measured)
    assert err.rule == "start_pose" and err.sample_time_s == 0.0
    assert err.values["joint"] == 6 and err.values["measured_rad"] == pytest.approx(measured[5])
    gate.check(traj, HOME + np.array([0, 0, 0, 0, 0, 0.4 * DEG, 0]))  # within 0.5°
    gate.revoke_all()


def test_joint_position_with_margin(gate):
    lim = gate.config.joints.arrays()
    target = HOME.copy()
    target[3] = lim.lower_rad[3] - 0.5 * DEG  # inside the hard limit, beyond limit − margin
    err = _reject(gate, plan_ptp(HOME, target, LIMITS))
    assert err.rule == "joint_position" and err.values["joint"] == 4
    assert err.values["q_rad"] < err.values["lower_rad"]
    assert 0.0 < err.sample_time_s < plan_ptp(HOME, target, LIMITS).duration_s


def test_joint_velocity_acceleration_and_jerk(gate, view_q):
    base = plan_ptp(HOME, view_q, LIMITS)
    k = 3.0  # the same path three times faster: v×3, a×9, j×27
    fast = _copy(base, t_s=base.t_s / k, qd=base.qd * k, qdd=base.qdd * k * k)
    err = _reject(gate, fast)
    assert err.rule == "joint_velocity" and abs(err.values["value"]) > err.values["limit"]
    v_ok = np.full(7, 0.3)
    # above every joint's limit (3 / 5 rad/s²): with phase synchronisation only the slowest joint of a
    # move reaches the profile's acceleration
    hi_acc = plan_ptp(HOME, view_q, MotionProfile(np.full(7, 1.2), np.full(7, 6.0), np.full(7, 60.0)))
    err = _reject(gate, hi_acc)
    assert err.rule == "joint_acceleration" and abs(err.values["value"]) > gate.config.joints.acceleration_rad_s2[0]
    hi_jerk = plan_ptp(HOME, view_q, MotionProfile(v_ok, np.full(7, 1.0), np.full(7, 60.0)))
    err = _reject(gate, hi_jerk)
    assert err.rule == "joint_jerk" and abs(err.values["value"]) > 20.0


def test_rest_at_both_ends_and_sample_structure(gate, view_q):
    base = plan_ptp(HOME, view_q, LIMITS)
    half = len(base.t_s) // 2
    cut = _copy(base, t_s=base.t_s[:half], q=base.q[:half], qd=base.qd[:half], qdd=base.qdd[:half])
    err = _reject(gate, cut)
    assert err.rule == "end_at_rest" and err.sample_time_s == pytest.approx(base.t_s[half - 1])
    moving = plan_ptp(HOME, view_q, LIMITS, qd0=np.full(7, 0.05))
    assert _reject(gate, moving).rule == "start_at_rest"
    coarse = plan_ptp(HOME, view_q, LIMITS, dt=0.05)
    err = _reject(gate, coarse)
    assert err.rule == "structure" and err.values["sample_period_s"] == pytest.approx(0.05)


def test_fields_that_disagree_are_refused(gate, view_q):
    base = plan_ptp(HOME, view_q, LIMITS)
    q = np.array(base.q)
    # positions nudged by a smooth 1 mrad bump the velocities know nothing about: within every
    # limit, but the fields disagree
    s = np.arange(len(base.t_s))
    q[:, 2] += 1e-3 * np.exp(-0.5 * ((s - 1000) / 40.0) ** 2)
    err = _reject(gate, _copy(base, q=q))
    assert err.rule == "consistency" and err.values["field"] == "velocity" and err.values["joint"] == 3
    assert 0.8 < err.sample_time_s < 1.0


def test_scanner_into_the_patient_or_bed_is_refused(gate, kin):
    r = kin.solve_view((np.array([0.45, 0.0, -0.03]), np.array([0.0, 0.0, -1.0])), VIEW)  # lens 2 cm above
    assert r.success
    slow = MotionLimitsConfig(speed_scale=0.2)
    err = _reject(gate, plan_ptp(VIEW, r.q, slow))
    assert err.rule == "keep_out" and err.values["zone"] == "patient_body"
    assert err.values["clearance_m"] < err.values["required_m"]


def test_leaving_the_workspace_is_refused(gate, kin):
    r = kin.solve_view((np.array([0.2, 0.93, 0.35]), np.array([0.0, 1.0, 0.0])), HOME)
    assert r.success
    err = _reject(gate, plan_ptp(HOME, r.q, MotionLimitsConfig(speed_scale=0.3)))
    assert err.rule == "workspace" and err.values["point_m"][1] > 0.85


def test_scanner_standoff_to_the_skin(gate, kin):
    skin = skin_patch()
    near = kin.solve_view((np.array([0.45, 0.0, 0.22]), np.array([0.0, 0.0, -1.0])), VIEW)  # 0.37 m
    far = kin.solve_view((np.array([0.45, 0.0, 0.42]), np.array([0.0, 0.0, -1.0])), VIEW)  # 0.57 m
    assert near.success and far.success
    slow = MotionLimitsConfig(speed_scale=0.2)
    err = _reject(gate, plan_ptp(VIEW, near.q, slow), ctx=GateContext(skin))
    assert err.rule == "standoff" and err.values["distance_m"] < 0.40
    gate.check(plan_ptp(VIEW, far.q, slow), VIEW, GateContext(skin))
    # the same move is fine without skin points: the rule is about the skin, not the space
    gate.check(plan_ptp(VIEW, near.q, slow), VIEW)
    gate.revoke_all()


def test_patient_zone_speed_and_retiming_with_the_gate_ratio(gate, view_q):
    fast = plan_ptp(HOME, view_q, MotionLimitsConfig(speed_scale=1.0, acceleration_rad_s2=[2.5] * 7,
                                                     jerk_rad_s3=[15.0] * 7))
    err = _reject(gate, fast, ctx=GateContext(skin_patch()))
    assert err.rule == "patient_speed" and err.values["speed_m_s"] > 0.25
    ratio = gate.speed_ratio(fast, GateContext(skin_patch()))
    assert ratio > 1.0
    slower = scale_to(fast, fast.duration_s * ratio * 1.1, MotionLimitsConfig(speed_scale=1.0))
    assert gate.speed_ratio(slower, GateContext(skin_patch())) <= 1.0
    gate.check(slower, HOME, GateContext(skin_patch()))
    gate.revoke_all()
    # the station's way (issue 18.1): at the joint limits, slowed just enough by the gate's own ratio
    from woundscan.drivers.kinova.motion import plan_within

    timed = plan_within(HOME, view_q, MotionLimitsConfig(), lambda tr: gate.speed_ratio(tr, GateContext(skin_patch())),
                        dt=0.01, margin=0.1)
    assert timed.ratio_at_limits > 1.0 and 0.8 < timed.ratio <= 0.9
    gate.check(timed.trajectory, HOME, GateContext(skin_patch()))
    gate.revoke_all()


def test_self_collision_is_refused(gate):
    err = _reject(gate, plan_ptp(HOME, FOLDED, MotionLimitsConfig(speed_scale=0.3)))
    assert err.rule == "collision"
    assert any("scanner" in a or "scanner" in b for a, b in err.values["pairs"])


def test_scanned_cloud_octree_blocks_an_arm_link(gate, kin, view_q):
    traj = plan_ptp(HOME, view_q, LIMITS)
    # a lump of "scanned surface" where the elbow passes mid-move, far from the scanner body
    elbow = kin.link_poses(traj.q[len(traj.t_s) // 2])["half_arm_2_link"][:3, 3]
    lump = elbow + np.random.default_rng(2).normal(scale=0.01, size=(300, 3))
    R, p = gate._batch.frames(traj.q)
    scanner_centres = p[:, 7]
    assert np.linalg.norm(scanner_centres - elbow, axis=1).min() > 0.2
    cfg = SafetyConfig.model_validate({"zones": {"min_standoff_m": 0.10, "patient_zone_distance_m": 0.0}})
    g = TrajectoryGate(cfg, kin, CollisionModel(kin, bench_obstacles()))
    err = _reject(g, traj, ctx=GateContext(lump))
    assert err.rule == "collision" and any("cloud" in pair for pair in err.values["pairs"])


def test_collision_checks_bound_the_motion_between_them(gate, view_q):
    for traj in (plan_ptp(HOME, view_q, LIMITS), plan_ptp(HOME, view_q, LIMITS, dt=0.02)):
        qs, ts = gate.collision_samples(traj)
        assert np.all(np.diff(ts) >= 0) and ts[0] == 0.0 and ts[-1] == pytest.approx(traj.duration_s)
        np.testing.assert_allclose(qs[-1], traj.q[-1], atol=1e-12)
        # densify between consecutive checks and measure how far any body point really moved
        fine = np.concatenate([qs[i] + np.linspace(0, 1, 6)[:, None] * (qs[i + 1] - qs[i])
                               for i in range(len(qs) - 1)])
        R, p = gate._batch.frames(fine)
        X, Y, Z = gate._body_xyz(R, p)
        pts = np.stack([X, Y, Z], axis=-1).reshape(len(qs) - 1, 6, -1, 3)
        moved = np.linalg.norm(pts - pts[:, :1], axis=-1).max()
        assert moved <= gate.check_spacing_m + 1e-12
        assert len(qs) >= 2


def test_the_arms_own_tighter_limits_win(view_q):
    kin = Gen3Kinematics()
    g = TrajectoryGate(SafetyConfig(), kin, CollisionModel(kin, bench_obstacles()))
    traj = plan_ptp(HOME, view_q, LIMITS)
    g.check(traj, HOME)
    upper = np.array(kin.limits.upper_rad)
    upper[2] = float(traj.q[:, 2].max()) - 0.01  # the arm reports a tighter J3 at connect time
    kin.tighten_limits(upper_rad=upper)
    assert _reject(g, traj).rule == "joint_position"


# ---------------------------------------------------------------- configuration
def test_safety_config_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"zones.bed.0.box.*lo .* must be below hi"):
        validate(SafetyConfig, {"zones": {"bed": [{"kind": "box", "name": "m", "lo": [0, 0, 0], "hi": [1, 1, -1]}]}})
    with pytest.raises(ConfigError, match="exceeds the Gen3 limit"):
        validate(SafetyConfig, {"joints": {"velocity_rad_s": [2.0] * 7}})
    with pytest.raises(ConfigError, match=r"zones.min_standoff_m = 0.05.*greater than or equal to 0.1"):
        validate(SafetyConfig, {"zones": {"min_standoff_m": 0.05}})
    with pytest.raises(ConfigError, match="gate.colision_margin_m: unknown setting"):
        validate(SafetyConfig, {"gate": {"colision_margin_m": 0.01}})
    cfg = validate(SafetyConfig, {"zones": {"patient": [
        {"kind": "cylinder", "name": "leg", "p0": [0.4, -0.6, -0.2], "p1": [0.4, 0.2, -0.2], "radius_m": 0.08}]}})
    assert cfg.zones.patient[0].signed_distance(np.array([0.4, 0.0, -0.2])) == pytest.approx(-0.08)
