"""Property-based tests of the trajectory gate against an independent brute-force oracle.

10 000 derandomised hypothesis examples — random joint targets, limit edges, scanner views (inside
the bed, grazing the skin, singular wrist), NaN / huge targets and mutations of valid trajectories
(time compression, spikes, truncation, zeroed fields, coarse resampling, start offsets, smuggled
NaN) — go through ``TrajectoryGate.check``. The oracle is written separately and simply:

* forward kinematics of the flange from the Gen3 user guide's classic DH table (not the URDF),
  link frames from Pinocchio's own ``link_poses`` (not the gate's batch FK);
* the robot as points sampled densely on the *true* shapes (the URDF's collision cylinders and
  boxes, the scanner housing box), not the gate's covering spheres;
* exact distances from every skin point to the scanner box;
* collision with coal at configurations spaced by a crude, independent motion bound (1.3 m per
  rad of every joint), not the gate's tighter one.

It returns, per rule, *violated* (sure, beyond every approximation of either side), *valid* (sure,
with a buffer covering the gate's conservative over-approximation) or *unsure*. The properties:
no trajectory the oracle finds violating gets through; none it finds valid is refused; a refusal
names a rule the oracle found violated or unsure.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.collision import CollisionConfig, CollisionModel, bench_obstacles
from woundscan.drivers.kinova.kinematics import Gen3Kinematics, JointLimits
from woundscan.drivers.kinova.motion import MotionError, MotionProfile, plan_ptp
from woundscan.core.trajectory import JointTrajectory
from woundscan.core.transforms import from_xyz_rpy
from woundscan.safety.gate import GateContext, GateRejection, TrajectoryGate
from woundscan.safety.limits import SafetyConfig

DEG = math.pi / 180
HOME = np.array([0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2])
VIEW = np.array([-0.197, 0.098, 2.953, -1.432, 0.018, -1.614, 1.951])
BASE_V, BASE_A, BASE_J = 1.2, 2.8, 18.0
HARD = JointLimits.gen3()
GEOMETRY_RULES = ("workspace", "keep_out", "standoff", "patient_speed", "collision")

SETTINGS = dict(derandomize=True, deadline=None, database=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                       HealthCheck.data_too_large])


def skin_patch(n=15) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-0.15, 0.15, n), np.linspace(-0.15, 0.15, n))
    return np.column_stack([0.45 + u.ravel(), v.ravel(), -0.15 - 0.3 * u.ravel() ** 2])


# ====================================================================== the oracle
def _dh_flange(Q: np.ndarray) -> np.ndarray:
    """N×4×4 T_base_flange from the user guide's classic DH table (a = 0)."""
    pi = math.pi
    rows = [(pi, 0.0, 0.0, None), (pi / 2, -0.2848, 0.0, 0), (pi / 2, -0.0118, pi, 1),
            (pi / 2, -0.4208, pi, 2), (pi / 2, -0.0128, pi, 3), (pi / 2, -0.3143, pi, 4),
            (pi / 2, 0.0, pi, 5), (pi, -0.1674, pi, 6)]
    n = len(Q)
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for alpha, d, off, j in rows:
        th = off + (Q[:, j] if j is not None else 0.0)
        ct, st_, ca, sa = np.cos(th), np.sin(th), math.cos(alpha), math.sin(alpha)
        A = np.zeros((n, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = ct, -st_ * ca, st_ * sa
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = st_, ct * ca, -ct * sa
        A[:, 2, 1], A[:, 2, 2], A[:, 2, 3], A[:, 3, 3] = sa, ca, d, 1.0
        T = T @ A
    return T


def _box_sd(p, lo, hi):
    """Signed distance of points (…×3) to an axis-aligned box, written plainly."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(p - c) - h
    return np.linalg.norm(np.clip(q, 0, None), axis=-1) + np.minimum(q.max(axis=-1), 0)


def _cyl_sd(p, p0, p1, r):
    p0, p1 = np.asarray(p0), np.asarray(p1)
    ax = (p1 - p0) / np.linalg.norm(p1 - p0)
    d = p - (p0 + p1) / 2
    t = d @ ax
    rad = np.linalg.norm(d - t[..., None] * ax, axis=-1)
    qa, qr = np.abs(t) - np.linalg.norm(p1 - p0) / 2, rad - r
    return np.hypot(np.clip(qa, 0, None), np.clip(qr, 0, None)) + np.minimum(np.maximum(qa, qr), 0)


def _zone_sd(zone, p):
    if zone.kind == "box":
        assert zone.yaw_rad == 0.0
        return _box_sd(p, zone.lo, zone.hi)
    return _cyl_sd(p, zone.p0, zone.p1, zone.radius_m)


def _grid(a, b, step):
    return np.linspace(a, b, max(2, int(math.ceil((b - a) / step)) + 1))


def _box_surface(size, step):
    h = np.asarray(size) / 2
    ax = [_grid(-h[i], h[i], step) for i in range(3)]
    out = []
    for k in range(3):
        u, v = [i for i in range(3) if i != k]
        U, V = np.meshgrid(ax[u], ax[v], indexing="ij")
        for s in (-1, 1):
            P = np.zeros((U.size, 3))
            P[:, k], P[:, u], P[:, v] = s * h[k], U.ravel(), V.ravel()
            out.append(P)
    return np.vstack(out)


def _cyl_surface(r, length, step):
    n_ang = max(8, int(math.ceil(2 * math.pi * r / step)))
    ang = np.linspace(0, 2 * math.pi, n_ang, endpoint=False)
    zs = _grid(-length / 2, length / 2, step)
    A, Zg = np.meshgrid(ang, zs)
    mantle = np.column_stack([r * np.cos(A.ravel()), r * np.sin(A.ravel()), Zg.ravel()])
    caps = [np.column_stack([rr * np.cos(ang), rr * np.sin(ang), np.full(n_ang, z)])
            for z in (-length / 2, length / 2) for rr in _grid(0, r, step)]
    return np.vstack([mantle, *caps])


class Oracle:
    STEP = 0.03  # surface sampling; no surface point is farther than ~STEP/√2 from a sample
    SAMPLING = 0.022
    FK_TOL = 0.002  # DH table vs URDF (the table rounds to 0.1 mm)
    SPHERES = 0.06  # the most the gate's covering spheres reach beyond the true shapes
    REACH = 1.3  # crude bound: no point of the arm is farther than this from any joint axis

    def __init__(self, kin: Gen3Kinematics, cfg: SafetyConfig, env, skin: np.ndarray) -> None:
        self.kin, self.cfg, self.skin = kin, cfg, skin
        z = cfg.zones
        self.box_c = np.asarray(z.scanner_body.center_m)
        self.box_h = np.asarray(z.scanner_body.size_m) / 2
        self.box_pts = self.box_c + _box_surface(z.scanner_body.size_m, self.STEP)  # scanner frame
        s = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
        self.box_corners = self.box_c + s * self.box_h
        self.T_fs = kin.T_flange_scanner
        self.link_pts: dict[str, np.ndarray] = {}
        for link in ET.fromstring(kin.urdf_text).findall("link"):
            name = link.get("name")
            if name == "base_link" or name not in gen3_urdf.LINKS:
                continue
            pts = []
            for col in link.findall("collision"):
                o = col.find("origin")
                T = from_xyz_rpy([float(v) for v in o.get("xyz").split()], [float(v) for v in o.get("rpy").split()])
                g = col.find("geometry")
                if g.find("cylinder") is not None:
                    c = g.find("cylinder")
                    P = _cyl_surface(float(c.get("radius")), float(c.get("length")), self.STEP)
                else:
                    P = _box_surface([float(v) for v in g.find("box").get("size").split()], self.STEP)
                pts.append(P @ T[:3, :3].T + T[:3, 3])
            self.link_pts[name] = np.vstack(pts)
        self.truth = CollisionModel(kin, env, CollisionConfig(env_margin_m=0.0, self_margin_m=0.0))
        self.buffer = CollisionModel(kin, env, CollisionConfig(env_margin_m=0.03, self_margin_m=0.03))
        self._bound = {nm: (P.mean(axis=0), float(np.linalg.norm(P - P.mean(axis=0), axis=1).max()))
                       for nm, P in [("scanner", self.box_pts), ("tcp", np.zeros((1, 3))), *self.link_pts.items()]}
        self._cache: dict[bytes, dict[str, str]] = {}
        self.geometry_runs = 0
        self.truth.set_cloud(skin, 0.01)
        self.buffer.set_cloud(skin, 0.01)

    # --- helpers -------------------------------------------------------------------------
    @staticmethod
    def _grade(slack: float, band: float) -> str:
        """slack ≥ 0 means the rule holds; the band is what either side may get wrong."""
        if slack < -band:
            return "violated"
        if slack >= band:
            return "valid"
        return "unsure"

    def judge(self, tr: JointTrajectory, measured) -> dict[str, str]:
        """Rule → violated / valid / unsure, joint rules first; geometry only if they all hold."""
        out: dict[str, str] = {}
        t, q, qd, qdd = (np.asarray(a, dtype=float) for a in (tr.t_s, tr.q, tr.qd, tr.qdd))
        mq = np.asarray(measured, dtype=float)
        cfg, g = self.cfg, self.cfg.gate
        if not all(np.isfinite(a).all() for a in (t, q, qd, qdd, mq)):
            return {"structure": "violated"}
        dt = np.diff(t)
        if np.any(dt <= 0) or t[0] != 0.0:
            return {"structure": "violated"}
        out["structure"] = self._grade(min(g.max_sample_period_s - dt.max(), g.max_duration_s - t[-1]), 1e-9)
        out["start_pose"] = self._grade(g.start_tolerance_rad - np.abs(q[0] - mq).max(), 1e-9)
        for rule, i in (("start_at_rest", 0), ("end_at_rest", -1)):
            out[rule] = self._grade(min(g.rest_velocity_rad_s - np.abs(qd[i]).max(),
                                        g.rest_acceleration_rad_s2 - np.abs(qdd[i]).max()), 1e-9)
        jl = cfg.joints
        m = jl.position_margin_rad
        lo = np.maximum(np.asarray(jl.lower_rad), self.kin.limits.lower_rad) + m
        hi = np.minimum(np.asarray(jl.upper_rad), self.kin.limits.upper_rad) - m
        out["joint_position"] = self._grade(float(min((q - lo).min(), (hi - q).min())), 1e-7)
        vmax = np.minimum(jl.velocity_rad_s, self.kin.limits.velocity_rad_s)
        amax, jmax = np.asarray(jl.acceleration_rad_s2), np.asarray(jl.jerk_rad_s3)
        rel = lambda val, lim: float(np.max(np.abs(val) / lim)) if len(val) else 0.0  # noqa: E731
        fv, fa, fj = (np.diff(x, axis=0) / dt[:, None] for x in (q, qd, qdd))
        out["joint_velocity"] = self._grade(1 - max(rel(qd, vmax), rel(fv, vmax)), 1e-6)
        out["joint_acceleration"] = self._grade(1 - max(rel(qdd, amax), rel(fa, amax)), 1e-6)
        out["joint_jerk"] = self._grade(1 - rel(fj, jmax), 1e-6)
        ev = np.abs(fv - 0.5 * (qd[1:] + qd[:-1])) / (jmax * dt[:, None] ** 2 / 12 + 1e-6)
        ea = np.abs(fa - 0.5 * (qdd[1:] + qdd[:-1])) / (jmax * dt[:, None] / 4 + 1e-6)
        out["consistency"] = self._grade(1 - max(float(ev.max()), float(ea.max())), 0.05)
        if any(v != "valid" for v in out.values()):
            return out
        key = hashlib.blake2b(t.tobytes() + q.tobytes(), digest_size=16).digest()
        if key not in self._cache:  # geometry depends on t and q only; many mutations keep both
            self._cache[key] = self._geometry(t, q)
            self.geometry_runs += 1
        out.update(self._cache[key])
        return out

    def _parts(self, q):
        """Per body part: its frames over the samples (R N×3×3, o N×3), its points in that frame and
        a bounding sphere (local centre, radius): the scanner box on the DH flange, the links on
        Pinocchio's link poses, the flange point itself."""
        T_f = _dh_flange(q)
        T_s = T_f @ self.T_fs
        parts = {"scanner": (T_s[:, :3, :3], T_s[:, :3, 3], self.box_pts),
                 "tcp": (T_f[:, :3, :3], T_f[:, :3, 3], np.zeros((1, 3)))}
        import pinocchio as pin

        model, data = self.kin.model, self.kin.model.createData()
        ids = {nm: self.kin.frame_ids[nm] for nm in self.link_pts}
        T = {nm: np.empty((len(q), 4, 4)) for nm in ids}
        for k, qk in enumerate(q):
            pin.framesForwardKinematics(model, data, qk)
            for nm, fid in ids.items():
                T[nm][k] = data.oMf[fid].homogeneous
        for nm, P in self.link_pts.items():
            parts[nm] = (T[nm][:, :3, :3], T[nm][:, :3, 3], P)
        return T_f, T_s, parts

    @staticmethod
    def _points(part):
        R, o, P = part
        return P @ R.transpose(0, 2, 1) + o[:, None]

    def _min_clearance(self, parts, sd_fn, enough: float) -> float:
        """min over parts and samples of sd_fn(points). Broad phase first: a part whose bounding
        sphere alone proves a clearance ≥ ``enough`` in every sample is not evaluated point by
        point (its lower bound is used)."""
        names = list(parts)
        centres = np.stack([parts[nm][0] @ self._bound[nm][0] + parts[nm][1] for nm in names], axis=1)
        radii = np.array([self._bound[nm][1] for nm in names])
        lower = sd_fn(centres).min(axis=0) - radii
        best = math.inf
        for k, nm in enumerate(names):
            if lower[k] >= enough:
                best = min(best, float(lower[k]))
            else:
                best = min(best, float(sd_fn(self._points(parts[nm])).min()))
        return best

    def _geometry(self, t, q) -> dict[str, str]:
        z = self.cfg.zones
        T_f, T_s, parts = self._parts(q)
        Rs, ps = T_s[:, :3, :3], T_s[:, :3, 3]
        buf = self.SPHERES + self.SAMPLING + self.FK_TOL
        ws = z.workspace
        inside = self._min_clearance(parts, lambda p: -_box_sd(p, ws.lo, ws.hi), buf)
        res = {"workspace": self._verdict(inside, 0.0)}
        keep = min(self._min_clearance(parts, lambda p, zn=zn: _zone_sd(zn, p),
                                       z.keep_out_margin_m + buf) for zn in z.keep_out)
        res["keep_out"] = self._verdict(keep, z.keep_out_margin_m)
        # exact skin → scanner-box distance: skin points in each sample's box frame
        loc = (self.skin[None] - ps[:, None]) @ Rs - self.box_c
        qb = np.abs(loc) - self.box_h
        d_skin = np.linalg.norm(np.clip(qb, 0, None), axis=-1) + np.minimum(qb.max(axis=-1), 0)
        sd = float(d_skin.min())
        band = self.FK_TOL
        res["standoff"] = ("violated" if sd < z.min_standoff_m - band else
                           "valid" if sd >= z.min_standoff_m + 0.04 + 0.009 + band else "unsure")
        # speed: scanner-box corners and the flange, finite differences
        corners = self.box_corners @ Rs.transpose(0, 2, 1) + ps[:, None]
        dt = np.diff(t)
        v_body = np.linalg.norm(np.diff(corners, axis=0), axis=-1).max(axis=1) / dt
        v_tcp = np.linalg.norm(np.diff(T_f[:, :3, 3], axis=0), axis=-1) / dt
        ps_cfg = self.cfg.patient_speed
        ratio = np.maximum(v_body / ps_cfg.max_body_speed_m_s, v_tcp / ps_cfg.max_tcp_speed_m_s)
        body = np.concatenate([self._points(parts["scanner"]), T_f[:, None, :3, 3]], axis=1)
        # the rule's patient zone: within the distance of a patient volume or of the skin points'
        # bounding box
        near = _box_sd(body, self.skin.min(axis=0), self.skin.max(axis=0)).min(axis=1)
        for zn in z.patient:
            near = np.minimum(near, _zone_sd(zn, body).min(axis=1))
        zd = z.patient_zone_distance_m
        surely_in = near <= zd - band
        maybe_in = near <= zd + self.SPHERES + self.SAMPLING + 0.009 + band
        if np.any((surely_in[:-1] | surely_in[1:]) & (ratio > 1.01)):
            res["patient_speed"] = "violated"
        elif np.all(ratio[maybe_in[:-1] | maybe_in[1:]] <= 0.99):
            res["patient_speed"] = "valid"
        else:
            res["patient_speed"] = "unsure"
        res["collision"] = self._collision(q)
        return res

    def _verdict(self, clearance: float, required: float) -> str:
        if clearance < required - self.FK_TOL:
            return "violated"
        if clearance >= required + self.SPHERES + self.SAMPLING + self.FK_TOL:
            return "valid"
        return "unsure"

    def _collision(self, q) -> str:
        # spacing 0.015 m: every configuration the gate checks is within 7.5 mm of one checked here,
        # so 30 mm of buffer here proves more than the gate's 20 mm margin there
        spacing = 0.015
        dense = [q[0]]
        for k in range(len(q) - 1):
            m = max(1, int(math.ceil(self.REACH * float(np.abs(q[k + 1] - q[k]).sum()) / spacing)))
            dense.extend(q[k] + f * (q[k + 1] - q[k]) for f in np.arange(1, m + 1) / m)
        if not any(self.buffer.in_collision(c) for c in dense):
            return "valid"  # clear by 30 mm everywhere, so certainly not touching
        if any(self.truth.in_collision(c) for c in dense):
            return "violated"
        return "unsure"


# ====================================================================== fixtures (module-level)
KIN = Gen3Kinematics()
CFG = SafetyConfig()
GATE = TrajectoryGate(CFG, KIN, CollisionModel(KIN, bench_obstacles()))
SKIN = skin_patch()
CTX = GateContext(SKIN, label="property")
ORACLE = Oracle(KIN, CFG, GATE.collision.obstacles, SKIN)
STARTS = [HOME, VIEW]


def _profile(scale: float) -> MotionProfile:
    return MotionProfile(np.full(7, BASE_V * scale), np.full(7, BASE_A * scale ** 2), np.full(7, BASE_J * scale ** 3))


def _run(tr: JointTrajectory, measured, counts: Counter) -> None:
    """The property, for one trajectory."""
    verdict = ORACLE.judge(tr, measured)
    violated = {r for r, v in verdict.items() if v == "violated"}
    unsure = {r for r, v in verdict.items() if v == "unsure"}
    try:
        issued = GATE.check(tr, measured, CTX)
    except GateRejection as e:
        assert not (verdict and all(v == "valid" for v in verdict.values()) and
                    set(verdict) >= set(GEOMETRY_RULES)), f"valid trajectory refused: {e}"
        allowed = violated | unsure
        if "collision" not in verdict and not violated:  # geometry not judged: a joint rule was unsure
            allowed |= set(GEOMETRY_RULES)
        assert e.rule in allowed, f"gate said {e.rule}, oracle {verdict}"
        counts["rejected"] += 1
        counts[f"rule:{e.rule}"] += 1
        if not violated:
            counts["rejected_unsure"] += 1
        return
    assert not violated, f"gate issued a trajectory the oracle finds violating {sorted(violated)}: {verdict}"
    GATE.verify(issued)  # consume it: the issued set stays small and the seal is exercised
    counts["issued"] += 1
    if unsure:
        counts["issued_unsure"] += 1


def _report(counts: Counter, n: int) -> None:
    print(dict(counts), "oracle geometry runs so far:", ORACLE.geometry_runs)
    assert counts["rejected"] + counts["issued"] + counts["unplannable"] == n


# ====================================================================== the properties
# Hypothesis draws a few values per example (categories, edge values, an RNG seed for the bulk
# numbers): drawing seven floats through strategies costs more than the gate check itself.
seeds = st.integers(0, 2 ** 32 - 1)


def test_random_joint_space_targets():
    counts: Counter = Counter()

    @settings(max_examples=1200, **SETTINGS)
    @given(start=st.sampled_from(range(len(STARTS))), seed=seeds, dt=st.sampled_from([0.02, 0.025, 0.03]))
    def prop(start, seed, dt):
        rng = np.random.default_rng(seed)
        q0 = STARTS[start]
        delta = rng.uniform(-0.12, 0.12, 7) * (rng.random(7) < 0.7)
        tr = plan_ptp(q0, q0 + delta, _profile(rng.uniform(0.15, 1.25)), dt=dt, joint_limits=HARD)
        _run(tr, q0, counts)

    prop()
    _report(counts, 1200)
    assert counts["issued"] >= 200 and counts["rejected"] >= 250
    for rule in ("structure", "joint_acceleration", "joint_jerk", "patient_speed"):
        assert counts[f"rule:{rule}"] > 0, counts


def test_joint_limit_edges():
    counts: Counter = Counter()
    lim = GATE._limits()
    edge_offsets = [0.0, 1e-9, -1e-9, 1e-7, -1e-7, 1e-4, -1e-4, 0.01, -0.01, 0.05]

    @settings(max_examples=1000, **SETTINGS)
    @given(start=st.sampled_from(range(len(STARTS))), joint=st.integers(0, 6), upper=st.booleans(),
           offset=st.sampled_from(edge_offsets), seed=seeds)
    def prop(start, joint, upper, offset, seed):
        rng = np.random.default_rng(seed)
        approach, scale = rng.uniform(0.005, 0.05), rng.uniform(0.05, 0.6)
        edge = lim[1][joint] if upper else lim[0][joint]
        inward = -1.0 if upper else 1.0
        q0 = STARTS[start].copy()
        q0[joint] = edge + inward * approach  # start just inside the edge, move onto / over it
        q1 = q0.copy()
        q1[joint] = edge - inward * offset
        try:
            tr = plan_ptp(q0, q1, _profile(scale), dt=0.02, joint_limits=HARD)
        except MotionError:
            counts["unplannable"] += 1  # beyond the hard limits: Ruckig's caller refuses first
            return
        _run(tr, q0, counts)

    prop()
    _report(counts, 1000)
    assert counts["rule:joint_position"] >= 100 and counts["issued"] >= 50


@pytest.fixture(scope="module")
def view_pool():
    """Approach moves near the wound: (kind, start, target). The start views the same spot along the
    same axis 0.12 m farther out, so each move is a short approach: valid views, grazing the skin,
    into the bed / patient, and onto the wrist singularity."""
    pool = []
    rng = np.random.default_rng(5)
    wound = np.array([0.45, 0.0, -0.15])
    for kind, standoffs, n in (("view", (0.47, 0.70), 10), ("graze", (0.34, 0.46), 10),
                               ("bed", (0.05, 0.22), 8)):
        for _ in range(n):
            tilt, az = rng.uniform(0, 35 * DEG), rng.uniform(0, 2 * math.pi)
            axis = -np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
            d = rng.uniform(*standoffs)
            target = KIN.solve_view((wound - axis * d, axis), VIEW, remember=False)
            if not target.success:
                continue
            start = KIN.solve_view((wound - axis * (d + 0.12), axis), target.q, remember=False)
            if start.success:
                pool.append((kind, start.q, target.q))
    for kind, q0, q1 in list(pool[:10]):
        s = q1.copy()
        s[5] = 0.0  # J6 = 0: J5 and J7 aligned, the wrist singularity
        pool.append(("singular", q1, s))
    assert len(pool) >= 30 and {k for k, *_ in pool} == {"view", "graze", "bed", "singular"}
    return pool


def test_scanner_view_targets(view_pool):
    counts: Counter = Counter()
    kinds: Counter = Counter()

    @settings(max_examples=600, **SETTINGS)
    @given(i=st.integers(0, len(view_pool) - 1), seed=seeds, dt=st.sampled_from([0.02, 0.025]))
    def prop(i, seed, dt):
        rng = np.random.default_rng(seed)
        frac, scale = rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.6)
        kind, q0, q_t = view_pool[i]
        tr = plan_ptp(q0, q0 + frac * (q_t - q0), _profile(scale), dt=dt, joint_limits=HARD)
        kinds[kind] += 1
        _run(tr, q0, counts)

    prop()
    _report(counts, 600)
    print(dict(kinds))
    assert set(kinds) == {"view", "graze", "bed", "singular"}
    assert counts["issued"] >= 100 and counts["rule:standoff"] + counts["rule:keep_out"] >= 50


def test_nan_inf_and_huge_targets():
    counts: Counter = Counter()
    bad = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e6, 40.0, -7.0, 7.0])

    @settings(max_examples=4200, **SETTINGS)
    @given(start=st.sampled_from(range(len(STARTS))), joint=st.integers(0, 6), value=bad,
           seed=seeds, smuggle=st.booleans())
    def prop(start, joint, value, seed, smuggle):
        duration = float(np.random.default_rng(seed).uniform(0.05, 2.0))
        q0 = STARTS[start]
        q1 = q0.copy()
        q1[joint] = value
        try:
            plan_ptp(q0, q1, _profile(0.5), dt=0.02)
            raise AssertionError("planner accepted a target outside every limit")
        except (ValueError, MotionError):
            pass
        # an attacker builds the samples by hand: a straight line to the bad target
        n = max(2, int(duration / 0.02) + 1)
        t = np.linspace(0.0, duration, n)
        s = t / duration
        finite = math.isfinite(value) and abs(value) < 1e100
        target = q1 if finite else q0
        q = q0 + np.outer(s, target - q0)
        qd = np.outer(np.full(n, 1.0 / duration), target - q0)
        try:
            tr = JointTrajectory(t, q, qd, np.zeros_like(q))
        except ValueError:
            counts["unplannable"] += 1
            return
        if smuggle or not finite:
            # written into the read-only arrays after construction (setflags), past the constructor's checks
            tr.q.setflags(write=True)
            tr.q[n // 2, joint] = value
        _run(tr, q0, counts)

    prop()
    _report(counts, 4200)
    assert counts["issued"] == 0 and counts["rule:structure"] > 0 and counts["rule:joint_position"] > 0


@pytest.fixture(scope="module")
def valid_pool():
    pool = []
    rng = np.random.default_rng(9)
    while len(pool) < 6:
        q0 = STARTS[len(pool) % 2]
        d = rng.uniform(-0.1, 0.1, 7)
        tr = plan_ptp(q0, q0 + d, _profile(0.5), dt=float(rng.choice([0.01, 0.02])))
        v = ORACLE.judge(tr, q0)
        if all(x == "valid" for x in v.values()) and "collision" in v:
            pool.append(tr)
    return pool


MUTATIONS = ["compress", "spike", "zero_qd", "zero_qdd", "truncate", "start_offset", "measured_nan",
             "resample", "smuggle_nan", "huge", "reverse_time", "identity"]


def test_mutations_of_valid_trajectories(valid_pool):
    counts: Counter = Counter()

    @settings(max_examples=3000, **SETTINGS)
    @given(i=st.integers(0, len(valid_pool) - 1), kind=st.sampled_from(MUTATIONS), seed=seeds,
           delta=st.sampled_from([1e-12, 1e-9, 1e-6, 1e-4, 1e-3, 1e-2, 0.1, 1.0, -1e-6, -1e-3, -0.1]))
    def prop(i, kind, seed, delta):
        rng = np.random.default_rng(seed)
        x, y, joint = rng.random(), rng.random(), int(rng.integers(0, 7))
        base = valid_pool[i]
        t, q, qd, qdd = (np.array(a) for a in (base.t_s, base.q, base.qd, base.qdd))
        n = len(t)
        k = int(x * (n - 1))
        measured = q[0].copy()
        if kind == "compress":
            f = 1.0 + 3.0 * y
            t, qd, qdd = t / f, qd * f, qdd * f * f
        elif kind == "spike":
            q[k, joint] += delta
        elif kind == "zero_qd":
            qd[k: k + 1 + int(y * 10), joint] = 0.0
        elif kind == "zero_qdd":
            qdd[k: k + 1 + int(y * 10), joint] = 0.0
        elif kind == "truncate":
            m = max(2, k)
            t, q, qd, qdd = t[:m], q[:m], qd[:m], qdd[:m]
        elif kind == "start_offset":
            measured[joint] += CFG.gate.start_tolerance_rad * (1.0 + delta) * (1 if y > 0.5 else -1)
        elif kind == "measured_nan":
            measured[joint] = math.nan
        elif kind == "resample":
            step = 1 + int(y * 3)
            idx = np.unique(np.r_[np.arange(0, n, step), n - 1])
            t, q, qd, qdd = t[idx], q[idx], qd[idx], qdd[idx]
        elif kind == "huge":
            q[k, joint] = 1e6 * (1 if y > 0.5 else -1)
        elif kind == "reverse_time":
            t, q, qd, qdd = t, q[::-1].copy(), -qd[::-1], qdd[::-1].copy()
            measured = q[0].copy()
        tr = JointTrajectory(t, q, qd, qdd)
        if kind == "smuggle_nan":
            tr.qdd.setflags(write=True)
            tr.qdd[k, joint] = math.nan
        _run(tr, measured, counts)

    prop()
    _report(counts, 3000)
    assert counts["issued"] >= 300 and counts["rejected"] >= 1000
    for rule in ("structure", "start_pose", "end_at_rest", "joint_velocity", "consistency"):
        assert counts[f"rule:{rule}"] > 0, counts
