"""The trajectory gate: the only path from planning to ``ArmClient.execute``.

``TrajectoryGate.check(trajectory, measured_q, context)`` either *issues* the trajectory (records
its fingerprint and returns it) or raises ``GateRejection`` naming the rule, the sample time and
the values. ``verify(trajectory)`` is the ``woundscan.core.trajectory.TrajectoryVerifier`` the arm
client is built with: it refuses (``GateBypassError``) anything the gate did not issue, anything
changed since, anything revoked (every supervisor stop revokes), anything older than
``gate.issue_ttl_s`` — and everything a second time: a trajectory is executed at most once.

Rules (names as reported in ``GateRejection.rule``), in the order they are evaluated; each is one
small function in the table ``RULES`` at the end of this module, tested alone in
``tests/test_safety_gate_rules.py``:

=====================  =====================================================================
``structure``          7 joints, finite values, sample period ≤ ``max_sample_period_s``,
                       duration ≤ ``max_duration_s``
``start_pose``         first sample within ``start_tolerance_rad`` of the *measured* joints
``start_at_rest``      |qd|, |qdd| at the first sample within the rest tolerances
``end_at_rest``        |qd|, |qdd| at the last sample within the rest tolerances
``joint_position``     every sample inside the limits minus ``position_margin_rad`` (the
                       tighter of config and the arm's own limits)
``joint_velocity``     max(|qd|, |Δq/Δt|) ≤ limit on every sample / interval
``joint_acceleration`` max(|qdd|, |Δqd/Δt|) ≤ limit
``joint_jerk``         |Δqdd/Δt| ≤ limit (finite differences)
``consistency``        q, qd, qdd agree (trapezoid rule within the error a jerk-limited
                       profile can have), so no field can lie about another
``workspace``          every body sphere and the TCP inside the workspace box
``keep_out``           every body sphere ≥ ``keep_out_margin_m`` from bed, patient, fixtures
``standoff``           scanner body ≥ ``min_standoff_m`` from every skin / scanned-cloud point
``patient_speed``      TCP and scanner-body speed ≤ limits while any of them is in the
                       patient zone: within ``patient_zone_distance_m`` of a patient volume
                       or of the skin points' bounding box (a box, not the points: cheaper,
                       and it can only make the zone larger)
``collision``          self and environment collision (coal) incl. the scanned cloud octree
=====================  =====================================================================

Every rule but ``collision`` is evaluated on every sample, vectorised: forward kinematics for all
samples at once from the Pinocchio model's joint placements (``BatchKinematics``), the robot as
covering spheres (``woundscan.safety.zones``), distances in closed form, the skin distance with one KD-tree
query for all samples.

Collision checks are subsampled. With R_k the largest distance from joint k's axis to any point
the joint moves (arm links downstream, vision module, scanner), no point of the robot moves more
than B = Σ_k |Δq_k| R_k between two configurations (along the trajectory, summed per interval;
the relative motion of two links is bounded by the same sum). Checks are placed so that B ≤
``collision_margin_m`` / 2 between consecutive checks — linearly interpolated between samples where
an interval is longer — and run on a private copy of the collision model whose shapes are
inflated by ``collision_margin_m``. A configuration between two checks is then within margin/2
of one that had ≥ margin clearance: the whole trajectory keeps ≥ margin/2 real clearance. The
private copy also means no planner can loosen the gate by tuning its own collision margins.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.collision import CollisionConfig, CollisionModel, Obstacle
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.core.trajectory import GateBypassError, JointTrajectory
from woundscan.core.transforms import make_T
from woundscan.safety.limits import SafetyConfig, SafetyError
from woundscan.safety.zones import BoxZone, CylinderZone, min_signed_distance, min_signed_distance_xyz

log = logging.getLogger(__name__)

DOF = 7
_EPS = 1e-9


class GateRejection(SafetyError):
    """A trajectory broke a safety rule. ``rule`` (see module docstring), ``sample_time_s`` of the
    first offending sample, ``values`` the numbers that broke it."""

    def __init__(self, rule: str, sample_time_s: float, values: dict[str, Any], message: str) -> None:
        self.rule = rule
        self.sample_time_s = float(sample_time_s)
        self.values = dict(values)
        self.detail = message
        super().__init__(f"safety gate: {rule} at t={self.sample_time_s:.3f} s: {message}")


@dataclass(frozen=True)
class Violation:
    rule: str
    sample_index: int
    sample_time_s: float
    values: dict[str, Any]
    message: str

    def error(self) -> GateRejection:
        return GateRejection(self.rule, self.sample_time_s, self.values, self.message)


@dataclass(frozen=True)
class GateContext:
    """Per-move inputs. ``skin_points``: N×3 base-frame points of the patient's skin — the scanned
    cloud plus any early estimate (vision-module depth) — for the standoff, the patient zone and
    the collision octree. Without skin points the standoff rule has nothing to measure against and
    only the keep-out volumes protect the patient: pass them for every move near the patient.
    ``label`` names the move in messages."""

    skin_points: NDArray[np.float64] | None = None
    label: str = ""


@dataclass
class GateReport:
    """Everything ``evaluate`` found; ``violations`` empty means the trajectory passes."""

    violations: list[Violation]
    collision_checks: int = 0
    max_patient_speed_ratio: float = 0.0  # max(speed / limit) inside the patient zone
    min_standoff_m: float = math.inf
    min_keep_out_clearance_m: float = math.inf
    times_s: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.violations


class BatchKinematics:
    """Forward kinematics of many configurations at once, from the Pinocchio model's own joint
    placements (revolute-z joints in a chain, as in ``gen3.urdf``). Cross-checked against
    ``Gen3Kinematics.link_poses`` in the tests."""

    def __init__(self, kinematics: Gen3Kinematics) -> None:
        m = kinematics.model
        if m.njoints != DOF + 1:
            raise ValueError(f"BatchKinematics: expected a {DOF}-joint chain, got {m.njoints - 1} joints")
        self._M_R = np.empty((DOF, 3, 3))
        self._M_p = np.empty((DOF, 3))
        for j in range(1, DOF + 1):
            if m.parents[j] != j - 1 or m.joints[j].shortname() != "JointModelRZ":
                raise ValueError(f"BatchKinematics: joint {m.names[j]} is not a revolute-z joint in a chain")
            self._M_R[j - 1] = m.jointPlacements[j].rotation
            self._M_p[j - 1] = m.jointPlacements[j].translation
        fl = m.frames[kinematics.flange_id]
        if fl.parentJoint != DOF:
            raise ValueError("BatchKinematics: the flange must hang off the last joint")
        self._F_R = np.array(fl.placement.rotation)
        self._F_p = np.array(fl.placement.translation)

    def frames(self, Q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(R N×8×3×3, p N×8×3): base-frame poses of joints 1..7 and the flange (index 7)."""
        Q = np.asarray(Q, dtype=np.float64)
        n = Q.shape[0]
        R = np.empty((n, DOF + 1, 3, 3))
        p = np.empty((n, DOF + 1, 3))
        Rc = np.broadcast_to(np.eye(3), (n, 3, 3))
        pc = np.zeros((n, 3))
        c, s = np.cos(Q), np.sin(Q)
        Rz = np.zeros((n, 3, 3))
        Rz[:, 2, 2] = 1.0
        for j in range(DOF):
            pc = pc + Rc @ self._M_p[j]
            Rz[:, 0, 0] = c[:, j]
            Rz[:, 0, 1] = -s[:, j]
            Rz[:, 1, 0] = s[:, j]
            Rz[:, 1, 1] = c[:, j]
            Rc = (Rc @ self._M_R[j]) @ Rz
            R[:, j], p[:, j] = Rc, pc
        p[:, DOF] = pc + Rc @ self._F_p
        R[:, DOF] = Rc @ self._F_R
        return R, p


def _zone_to_obstacle(z: BoxZone | CylinderZone) -> Obstacle:
    if isinstance(z, BoxZone):
        lo, hi = np.asarray(z.lo), np.asarray(z.hi)
        c, yaw = (lo + hi) / 2, z.yaw_rad
        Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0, 0, 1.0]])
        return Obstacle(f"zone:{z.name}", "box", tuple(hi - lo), make_T(Rz, c))
    p0, p1 = np.asarray(z.p0), np.asarray(z.p1)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    zc = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(zc[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    xc = np.cross(helper, zc)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    return Obstacle(f"zone:{z.name}", "cylinder", (z.radius_m, length), make_T(np.column_stack([xc, yc, zc]),
                                                                               (p0 + p1) / 2))

def _covering_row(size: NDArray[np.float64], long_axis: int, cross_halfdiag: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sphere centres (in the shape frame) and radii covering a prism of ``size`` along one axis."""
    length = float(size[long_axis])
    n = max(1, math.ceil(length / max(cross_halfdiag, 1e-6)))
    h = length / n
    centres = np.zeros((n, 3))
    centres[:, long_axis] = (np.arange(n) + 0.5) * h - length / 2
    return centres, np.full(n, math.sqrt(cross_halfdiag ** 2 + (h / 2) ** 2))


def _urdf_covering_spheres(urdf_text: str):
    """For every collision primitive (cylinder or box) of the moving links in the URDF: (link name,
    frame index in ``BatchKinematics.frames``, sphere centres in the link frame, radii). Every point
    of a primitive is inside one of its spheres (tested)."""
    import xml.etree.ElementTree as ET

    from woundscan.core.transforms import from_xyz_rpy

    root = ET.fromstring(urdf_text)
    frame_of = {name: i - 1 for i, name in enumerate(gen3_urdf.LINKS) if i >= 1}
    out = []
    for link in root.findall("link"):
        name = link.get("name")
        if name not in frame_of:
            continue
        for col in link.findall("collision"):
            o = col.find("origin")
            xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
            T = from_xyz_rpy(xyz, rpy)
            g = col.find("geometry")
            if g is None:
                raise ValueError(f"URDF link {name!r}: a collision element has no geometry")
            cyl, box = g.find("cylinder"), g.find("box")
            if cyl is not None:
                r, length = float(cyl.get("radius", "nan")), float(cyl.get("length", "nan"))
                c, rr = _covering_row(np.array([2 * r, 2 * r, length]), 2, r)
            elif box is not None:
                size = np.array([float(v) for v in box.get("size", "nan nan nan").split()])
                ax = int(np.argmax(size))
                c, rr = _covering_row(size, ax, 0.5 * float(np.linalg.norm(np.delete(size, ax))))
            else:
                raise ValueError(f"safety gate: unsupported collision geometry on link {name!r}")
            out.append((name, frame_of[name], c @ T[:3, :3].T + T[:3, 3], rr))
    if not out:
        raise ValueError("safety gate: the URDF has no collision shapes for the moving links")
    return out


@dataclass
class _Issued:
    t_monotonic: float
    label: str


class TrajectoryGate:
    """See the module docstring. Thread-safe: ``verify`` may run in the client's thread."""

    def __init__(self, config: SafetyConfig, kinematics: Gen3Kinematics, collision: CollisionModel) -> None:
        self.config = config
        self.kin = kinematics
        self._batch = BatchKinematics(kinematics)
        g = config.gate
        # the private collision copy: the station's obstacles plus our keep-out zones, our margins
        env = [o for o in collision.obstacles if not o.name.startswith("zone:")]
        names = {o.name for o in env}
        env += [_zone_to_obstacle(z) for z in config.zones.keep_out if f"zone:{z.name}" not in names]
        self._collision_margin_m = min(g.collision_margin_m, 0.05)  # coal self margin is capped at 5 cm
        self.collision = CollisionModel(kinematics, env, CollisionConfig(
            env_margin_m=self._collision_margin_m, self_margin_m=self._collision_margin_m,
            cloud_resolution_m=g.cloud_resolution_m))
        self.check_spacing_m = self._collision_margin_m / 2.0
        self._lock = threading.Lock()  # the issued set (verify runs in the client's context)
        self._eval_lock = threading.Lock()
        self._issued: dict[bytes, _Issued] = {}
        self._skin_key: bytes | None = None
        self._skin_tree: cKDTree | None = None
        self._tool_version = -1
        self._build_bodies()

    # ------------------------------------------------------------------ body model
    def _build_bodies(self) -> None:
        """Covering spheres per frame (frame index into BatchKinematics.frames), motion-bound radii."""
        kin = self.kin
        self._tool_version = kin.tool_version
        T_fs = kin.T_flange_scanner
        body = self.config.zones.scanner_body
        centres_s, radii_s = body.covering_spheres()
        self._scanner_centres_f = centres_s @ T_fs[:3, :3].T + T_fs[:3, 3]  # in the flange frame
        self._scanner_radii = radii_s
        self._scanner_corners_f = body.corners() @ T_fs[:3, :3].T + T_fs[:3, 3]

        # arm links: the URDF's own collision primitives, each covered by a row of spheres; the
        # base link is bolted to the pedestal and not checked
        frame_idx, local, radii, names = [], [], [], []
        for link, fi, centres, rr in _urdf_covering_spheres(kin.urdf_text):
            for c, r in zip(centres, rr):
                frame_idx.append(fi)
                local.append(c)
                radii.append(float(r))
                names.append(link)
        for c, r in zip(self._scanner_centres_f, self._scanner_radii):
            frame_idx.append(7)
            local.append(c)
            radii.append(float(r))
            names.append("scanner_body")
        self._sph_frame = np.asarray(frame_idx)
        self._sph_local = np.asarray(local)
        self._sph_radius = np.asarray(radii)
        self._sph_name = names
        self._sph_scanner = np.asarray([n == "scanner_body" for n in names])
        order = np.argsort(self._sph_frame, kind="stable")  # group by frame: contiguous column slices
        self._sph_frame, self._sph_local, self._sph_radius = (self._sph_frame[order], self._sph_local[order],
                                                              self._sph_radius[order])
        self._sph_name = [self._sph_name[i] for i in order]
        self._sph_scanner = self._sph_scanner[order]
        self._frame_groups = [(int(f), int(np.searchsorted(self._sph_frame, f, "left")),
                               int(np.searchsorted(self._sph_frame, f, "right"))) for f in np.unique(self._sph_frame)]

        # motion bound: R_k ≥ distance from joint k's origin to any point downstream of it, in
        # every configuration: the chain of (constant) distances between joint origins, then the
        # point's offset in its own frame (triangle inequality)
        seg = np.array([float(np.linalg.norm(self._batch._M_p[j + 1])) for j in range(DOF - 1)]
                       + [float(np.linalg.norm(self._batch._F_p))])  # frame j → frame j+1
        reach = np.zeros(DOF)
        off_sph = np.linalg.norm(self._sph_local, axis=1) + self._sph_radius
        off_cor = float(np.linalg.norm(self._scanner_corners_f, axis=1).max())
        for k in range(DOF):
            best = off_cor + float(seg[k:].sum())
            for fi, off in zip(self._sph_frame, off_sph):
                if fi >= k:
                    best = max(best, float(seg[k:fi].sum()) + float(off))
            reach[k] = best
        self.reach_m = reach

    def _body_xyz(self, R: NDArray[np.float64], p: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Base-frame sphere centres for N configurations as three N×S arrays (one matmul per frame)."""
        n, S = R.shape[0], len(self._sph_radius)
        out = np.empty((3, n, S))
        for f, a, b in self._frame_groups:
            W = R[:, f] @ self._sph_local[a:b].T + p[:, f, :, None]  # N×3×k
            out[:, :, a:b] = W.transpose(1, 0, 2)
        return out[0], out[1], out[2]

    # ------------------------------------------------------------------ issuing / verifying
    def verify(self, trajectory: JointTrajectory) -> None:
        """``TrajectoryVerifier``: raise ``GateBypassError`` unless the gate issued exactly this, once."""
        if not isinstance(trajectory, JointTrajectory):
            raise GateBypassError(f"safety gate: not a JointTrajectory: {type(trajectory).__name__}")
        fp = trajectory.fingerprint()
        with self._lock:
            entry = self._issued.pop(fp, None)
        if entry is None:
            raise GateBypassError("safety gate: this trajectory was not issued by the gate, was changed after "
                                  "the check, was revoked by a stop, or was already executed")
        age = time.monotonic() - entry.t_monotonic
        if age > self.config.gate.issue_ttl_s:
            raise GateBypassError(f"safety gate: trajectory issued {age:.1f} s ago, older than "
                                  f"{self.config.gate.issue_ttl_s:g} s: check it again")

    def revoke_all(self, *_: object) -> int:
        """Forget every issued, not yet executed trajectory (a supervisor stop listener). Returns how many."""
        with self._lock:
            n = len(self._issued)
            self._issued.clear()
        if n:
            log.warning("safety gate: revoked %d issued trajectories", n)
        return n

    @property
    def issued_count(self) -> int:
        with self._lock:
            return len(self._issued)

    def check(self, trajectory: JointTrajectory, measured_q: ArrayLike,
              context: GateContext | None = None) -> JointTrajectory:
        """Issue ``trajectory`` if it passes every rule, else raise ``GateRejection`` (the first rule broken)."""
        return self._issue(trajectory, measured_q, context, RULES)

    def _issue(self, trajectory: JointTrajectory, measured_q: ArrayLike, context: GateContext | None,
               table: "tuple[Rule, ...]") -> JointTrajectory:
        report = self.evaluate(trajectory, measured_q, context, stop_at_first=True, table=table)
        if report.violations:
            v = report.violations[0]
            label = (context.label + ": ") if context is not None and context.label else ""
            log.info("safety gate refused %s%s", label, v.error())
            raise v.error()
        fp = trajectory.fingerprint()
        with self._lock:
            now = time.monotonic()
            ttl = self.config.gate.issue_ttl_s
            for k in [k for k, e in self._issued.items() if now - e.t_monotonic > ttl]:
                del self._issued[k]
            self._issued[fp] = _Issued(now, context.label if context is not None else "")
        return trajectory

    def speed_ratio(self, trajectory: JointTrajectory, context: GateContext | None = None) -> float:
        """max(speed / limit) inside the patient zone: > 1 means slow the move down by at least this factor."""
        report = self.evaluate(trajectory, trajectory.q[0], context, stop_at_first=False, rules={"patient_speed"})
        return report.max_patient_speed_ratio

    # ------------------------------------------------------------------ evaluation
    def _limits(self):
        a = self.config.joints.arrays()
        kl = self.kin.limits  # the arm's own limits (tightened at connect time): the tighter wins
        m = self.config.joints.position_margin_rad
        lo = np.maximum(a.lower_rad, kl.lower_rad + m)
        hi = np.minimum(a.upper_rad, kl.upper_rad - m)
        v = np.minimum(a.velocity_rad_s, kl.velocity_rad_s)
        return lo, hi, v, a.acceleration_rad_s2, a.jerk_rad_s3

    def _skin(self, points: NDArray[np.float64] | None) -> tuple[cKDTree | None, float]:
        """(KD-tree of the thinned skin points, distance correction in m); cached by content."""
        if points is None:
            return None, 0.0
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        p = p[np.isfinite(p).all(axis=1)]
        if len(p) == 0:
            return None, 0.0
        key = hashlib.blake2b(p.tobytes(), digest_size=16).digest()
        v = self.config.gate.skin_voxel_m
        if key != self._skin_key:
            if v > 0:
                # one point per voxel: any skin point is within the voxel diagonal of a kept one
                cells = np.floor(p / v).astype(np.int64)
                _, first = np.unique(cells, axis=0, return_index=True)
                thin = p[np.sort(first)]
            else:
                thin = p
            with self._lock:
                self._skin_tree = cKDTree(thin)
                self.collision.set_cloud(p, self.config.gate.cloud_resolution_m)
                self._skin_key = key
        return self._skin_tree, (v * math.sqrt(3.0) if v > 0 else 0.0)

    def evaluate(self, trajectory: JointTrajectory, measured_q: ArrayLike, context: GateContext | None = None,
                 *, stop_at_first: bool = False, rules: set[str] | None = None,
                 table: "tuple[Rule, ...] | None" = None) -> GateReport:
        """Run the rules (``table``, default ``RULES``) without issuing. ``stop_at_first`` returns at the
        first broken rule.

        Evaluations are serialised: a new skin cloud rebuilds the private collision model, which
        must not happen under another thread's collision checks."""
        with self._eval_lock:
            return self._evaluate(trajectory, measured_q, context, stop_at_first, rules, table or RULES)

    def position_window(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lower, upper) joint positions a normal move must stay within: the limits minus the margin."""
        lo, hi = self._limits()[:2]
        return lo.copy(), hi.copy()

    def check_recovery(self, trajectory: JointTrajectory, measured_q: ArrayLike, *, enabling_held: bool,
                       context: GateContext | None = None) -> JointTrajectory:
        """Issue a *recovery* move: an arm with joints beyond the position margin back inside.

        ``check`` refuses any move that starts beyond the margin, so an arm left there (a joint-limit
        fault, a manual move) has no other way back. Here ``RECOVERY_RULES`` apply: every rule of
        ``RULES`` except ``joint_position``, which becomes ``recovery_joint_position`` (only a joint
        the *measured* pose has beyond the margin may be outside it, and then each sample must be no
        further out than the one before and the last one inside; every other joint keeps the normal
        rule), plus ``recovery_speed`` (every joint at most ``gate.recovery_speed_rad_s``). The
        operator must hold the enabling device: ``enabling_held`` is the supervisor's reading."""
        label = (context.label + ": ") if context is not None and context.label else ""
        if not enabling_held:
            e = GateRejection("recovery_enabling", 0.0, {}, "a recovery move needs the enabling device held "
                                                            "(middle position)")
            log.info("safety gate refused %s%s", label, e)
            raise e
        mq = np.asarray(measured_q, dtype=np.float64).reshape(-1)
        lo, hi = self._limits()[:2]
        if mq.shape == (DOF,) and not np.any((mq < lo - _EPS) | (mq > hi + _EPS)):
            e = GateRejection("recovery_not_needed", 0.0, {}, "every joint is inside the position margin: "
                                                              "use an ordinary move")
            log.info("safety gate refused %s%s", label, e)
            raise e
        return self._issue(trajectory, measured_q, context, RECOVERY_RULES)

    def _evaluate(self, trajectory: JointTrajectory, measured_q: ArrayLike, context: GateContext | None,
                  stop_at_first: bool, rules: set[str] | None, table: "tuple[Rule, ...]" = ()) -> GateReport:
        t_start = time.perf_counter()
        ev = _Evaluation(self, trajectory, measured_q, context or GateContext())
        for rule in table or RULES:
            if not rule.always and rules is not None and rule.name not in rules:
                continue
            t_rule = time.perf_counter()
            found = rule.check(ev)
            ev.report.times_s[rule.kind] = ev.report.times_s.get(rule.kind, 0.0) + time.perf_counter() - t_rule
            if found:
                ev.report.violations.extend(found[:1] if stop_at_first else found)
                if stop_at_first or rule.always:
                    break
        ev.report.times_s["total"] = time.perf_counter() - t_start
        return ev.report

    def segment_violations(self, q_from: ArrayLike, q_to: ArrayLike, context: GateContext | None = None, *,
                           rules: frozenset[str] = frozenset({"workspace", "keep_out", "standoff"}),
                           spacing_m: float = 0.002) -> list[Violation]:
        """What ``rules`` find along the straight joint-space segment ``q_from`` → ``q_to`` — the path a
        phase-synchronised rest-to-rest move takes (``woundscan.drivers.kinova.motion.plan_ptp``) —
        sampled so no robot point moves more than ``spacing_m`` between samples. For planners: a view
        whose segment breaks a rule here is one the gate would refuse to move to."""
        q0 = np.asarray(q_from, dtype=np.float64).reshape(-1)
        q1 = np.asarray(q_to, dtype=np.float64).reshape(-1)
        bound = float(np.abs(q1 - q0) @ self.reach_m)
        n = max(2, math.ceil(bound / spacing_m) + 1)
        q = q0 + np.linspace(0.0, 1.0, n)[:, None] * (q1 - q0)
        # the sample times only have to satisfy the structure rule; no time-dependent rule is run
        t = np.arange(n, dtype=np.float64) * min(self.config.gate.max_sample_period_s, self.config.gate.max_duration_s / n)
        zeros = np.zeros_like(q)
        return self.evaluate(JointTrajectory(t, q, zeros, zeros), q0, context, stop_at_first=True,
                             rules=set(rules)).violations

    def collision_samples(self, trajectory: JointTrajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(configurations, times) where collisions are checked: consecutive ones at most
        ``check_spacing_m`` of robot motion apart (see module docstring), first and last included."""
        q, t = trajectory.q, trajectory.t_s
        b = np.abs(np.diff(q, axis=0)) @ self.reach_m  # motion bound per interval (m)
        u = np.concatenate([[0.0], np.cumsum(b)])
        total = float(u[-1])
        m = max(1, math.ceil(total / self.check_spacing_m - 1e-12))
        uc = np.linspace(0.0, total, m + 1)
        if total <= 0.0:
            return q[[0]], t[[0]]
        idx = np.clip(np.searchsorted(u, uc, side="right") - 1, 0, len(t) - 2)
        span = u[idx + 1] - u[idx]
        f = np.where(span > 0, (uc - u[idx]) / np.where(span > 0, span, 1.0), 0.0)
        f = np.clip(f, 0.0, 1.0)
        qc = q[idx] + f[:, None] * (q[idx + 1] - q[idx])
        tc = t[idx] + f * (t[idx + 1] - t[idx])
        return qc, tc


# ---------------------------------------------------------------------------------------------------
# The rules, one small function each, in evaluation order (the module docstring's table). A rule gets
# the evaluation (the trajectory, the measured pose, limits, and geometry computed once for all rules
# that need it) and returns what it found, first offence first.


class _Evaluation:
    """Shared inputs of one evaluation; derived arrays are computed on first use and kept."""

    def __init__(self, gate: TrajectoryGate, trajectory: JointTrajectory, measured_q: ArrayLike,
                 context: GateContext) -> None:
        self.gate, self.ctx = gate, context
        self.t, self.q, self.qd, self.qdd = trajectory.t_s, trajectory.q, trajectory.qd, trajectory.qdd
        self.trajectory = trajectory
        self.mq = np.asarray(measured_q, dtype=np.float64).reshape(-1)
        self.n = len(self.t)
        self.report = GateReport([])
        self._cache: dict[str, Any] = {}

    def violation(self, rule: str, idx: int, values: dict[str, Any], msg: str) -> Violation:
        i = int(np.clip(idx, 0, self.n - 1))
        return Violation(rule, i, float(self.t[i]), values, msg)

    def _memo(self, key: str, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def dt(self) -> NDArray[np.float64]:
        return self._memo("dt", lambda: np.diff(self.t))

    @property
    def limits(self):
        return self._memo("limits", self.gate._limits)

    def finite_differences(self):
        """(Δq/Δt, Δqd/Δt, Δqdd/Δt) per interval."""
        dt = self.dt[:, None]
        return self._memo("fd", lambda: (np.diff(self.q, axis=0) / dt, np.diff(self.qd, axis=0) / dt,
                                         np.diff(self.qdd, axis=0) / dt))

    def geometry(self):
        """(R, p, X, Y, Z): frame rotations/origins and body-sphere centres for every sample."""
        def make():
            gate = self.gate
            if gate._tool_version != gate.kin.tool_version:
                gate._build_bodies()
            R, p = gate._batch.frames(self.q)
            return (R, p, *gate._body_xyz(R, p))
        return self._memo("geometry", make)

    def skin(self):
        """(KD-tree of the skin points, distance correction); also gives the collision copy the cloud."""
        return self._memo("skin", lambda: self.gate._skin(self.ctx.skin_points))

    def scanner_spheres(self):
        """(X, Y, Z, radii) of the scanner body's spheres, each N×K."""
        def make():
            _, _, X, Y, Z = self.geometry()
            cols = self.gate._sph_scanner
            return X[:, cols], Y[:, cols], Z[:, cols], self.gate._sph_radius[cols]
        return self._memo("scanner", make)


def _rule_structure(ev: _Evaluation) -> list[Violation]:
    t, q, qd, qdd, mq = ev.t, ev.q, ev.qd, ev.qdd, ev.mq
    finite = all(np.all(np.isfinite(a)) for a in (t, q, qd, qdd)) and bool(np.all(np.isfinite(mq)))
    if q.ndim != 2 or q.shape[1] != DOF or mq.shape != (DOF,) or not finite:
        return [ev.violation("structure", 0, {"dof": int(q.shape[1]) if q.ndim == 2 else -1,
                                              "measured_dof": int(mq.size), "finite": finite},
                             f"need {DOF} joints and finite values (trajectory {q.shape}, measured {mq.shape}, "
                             f"finite={finite})")]
    found = []
    dt, g = ev.dt, ev.gate.config.gate
    if np.any(dt <= 0) or abs(t[0]) > 1e-12:
        found.append(ev.violation("structure", int(np.argmax(dt <= 0)) if np.any(dt <= 0) else 0, {},
                                  "sample times must start at 0 and increase strictly"))
    elif float(dt.max()) > g.max_sample_period_s + 1e-12:
        i = int(np.argmax(dt))
        found.append(ev.violation("structure", i, {"sample_period_s": float(dt[i]), "max_s": g.max_sample_period_s},
                                  f"samples {dt[i] * 1000:.1f} ms apart (max {g.max_sample_period_s * 1000:.1f} ms): "
                                  f"motion between samples would go unchecked"))
    if t[-1] > g.max_duration_s:
        found.append(ev.violation("structure", ev.n - 1, {"duration_s": float(t[-1]), "max_s": g.max_duration_s},
                                  f"duration {t[-1]:.1f} s exceeds {g.max_duration_s:g} s"))
    return found


def _rule_start_pose(ev: _Evaluation) -> list[Violation]:
    tol = ev.gate.config.gate.start_tolerance_rad
    dev = np.abs(ev.q[0] - ev.mq)
    if float(dev.max()) <= tol:
        return []
    j = int(np.argmax(dev))
    return [ev.violation("start_pose", 0, {"joint": j + 1, "trajectory_rad": float(ev.q[0, j]),
                                           "measured_rad": float(ev.mq[j]), "tolerance_rad": tol},
                         f"starts {math.degrees(dev[j]):.3f}° from the measured pose at joint_{j + 1} "
                         f"(tolerance {math.degrees(tol):.3f}°)")]


def _at_rest(rule: str, i: int, ev: _Evaluation) -> list[Violation]:
    g = ev.gate.config.gate
    v_, a_ = np.abs(ev.qd[i]), np.abs(ev.qdd[i])
    if float(v_.max()) <= g.rest_velocity_rad_s and float(a_.max()) <= g.rest_acceleration_rad_s2:
        return []
    j = int(np.argmax(np.maximum(v_ / g.rest_velocity_rad_s, a_ / g.rest_acceleration_rad_s2)))
    return [ev.violation(rule, i, {"joint": j + 1, "velocity_rad_s": float(ev.qd[i, j]),
                                   "acceleration_rad_s2": float(ev.qdd[i, j])},
                         f"joint_{j + 1} not at rest (qd {ev.qd[i, j]:.4f} rad/s, qdd {ev.qdd[i, j]:.4f} rad/s²)")]


def _rule_start_at_rest(ev: _Evaluation) -> list[Violation]:
    return _at_rest("start_at_rest", 0, ev)


def _rule_end_at_rest(ev: _Evaluation) -> list[Violation]:
    return _at_rest("end_at_rest", ev.n - 1, ev)


def _rule_joint_position(ev: _Evaluation) -> list[Violation]:
    lo, hi = ev.limits[:2]
    q = ev.q
    bad = (q < lo - _EPS) | (q > hi + _EPS)
    if not bad.any():
        return []
    i, j = (int(k) for k in np.unravel_index(int(np.argmax(bad)), bad.shape))
    margin = math.degrees(ev.gate.config.joints.position_margin_rad)
    return [ev.violation("joint_position", i, {"joint": j + 1, "q_rad": float(q[i, j]),
                                               "lower_rad": float(lo[j]), "upper_rad": float(hi[j])},
                         f"joint_{j + 1} at {q[i, j]:.4f} rad outside [{lo[j]:.4f}, {hi[j]:.4f}] "
                         f"(limits minus {margin:.1f}° margin)")]


def _rule_recovery_joint_position(ev: _Evaluation) -> list[Violation]:
    """``joint_position`` of a recovery move: a joint the measured pose has beyond the margin moves
    monotonically inward (no sample further out than the one before, also once inside; the first no
    further out than the measured pose plus the start tolerance) and ends inside; the other joints stay
    inside throughout."""
    lo, hi = ev.limits[:2]
    q, mq = ev.q, ev.mq
    out_hi, out_lo = mq > hi + _EPS, mq < lo - _EPS
    tol = ev.gate.config.gate.start_tolerance_rad
    for j in range(DOF):
        if not (out_hi[j] or out_lo[j]):
            continue
        s = 1.0 if out_hi[j] else -1.0  # the outward direction
        excess = s * (q[:, j] - (hi[j] if out_hi[j] else lo[j]))  # > 0: beyond the margin
        before = np.concatenate([[s * (mq[j] - (hi[j] if out_hi[j] else lo[j])) + tol], excess[:-1]])
        worse = np.flatnonzero(excess > before + 1e-9)  # strictly no sample outward, inside the margin too
        if worse.size:
            i = int(worse[0])
            return [ev.violation("recovery_joint_position", i, {"joint": j + 1, "q_rad": float(q[i, j]),
                                                                "previous_rad": float(q[max(i - 1, 0), j])},
                                 f"joint_{j + 1} moves outward at {q[i, j]:.4f} rad: a recovery move may only "
                                 f"bring it back inside [{lo[j]:.4f}, {hi[j]:.4f}]")]
        if excess[-1] > _EPS or q[-1, j] < lo[j] - _EPS or q[-1, j] > hi[j] + _EPS:
            return [ev.violation("recovery_joint_position", ev.n - 1, {"joint": j + 1, "q_rad": float(q[-1, j])},
                                 f"joint_{j + 1} ends at {q[-1, j]:.4f} rad, not back inside "
                                 f"[{lo[j]:.4f}, {hi[j]:.4f}]")]
    inside = ~(out_hi | out_lo)
    bad = ((q < lo - _EPS) | (q > hi + _EPS)) & inside
    if bad.any():
        i, j = (int(k) for k in np.unravel_index(int(np.argmax(bad)), bad.shape))
        return [ev.violation("recovery_joint_position", i, {"joint": j + 1, "q_rad": float(q[i, j])},
                             f"joint_{j + 1} at {q[i, j]:.4f} rad outside [{lo[j]:.4f}, {hi[j]:.4f}] (only a "
                             f"joint already beyond the margin may be outside it)")]
    return []


def _rule_recovery_speed(ev: _Evaluation) -> list[Violation]:
    lim = np.full(DOF, ev.gate.config.gate.recovery_speed_rad_s)
    found = _derivative_limit("recovery_velocity", ev.qd, ev.finite_differences()[0], lim, "rad/s", ev)
    return [dataclasses.replace(v, rule="recovery_speed", message=v.message + " (recovery speed)") for v in found]


def _derivative_limit(rule: str, sampled, fd, lim, unit: str, ev: _Evaluation) -> list[Violation]:
    """max(|sampled|, |finite difference|) ≤ limit; the earliest offending sample or interval is named."""
    tol = lim * (1.0 + 1e-9) + 1e-9
    bad_fd = np.abs(fd) - tol > 0
    bad_s = (np.abs(sampled) - tol > 0) if sampled is not None else np.zeros_like(ev.q, dtype=bool)
    if not (bad_fd.any() or bad_s.any()):
        return []
    cand = []
    if bad_s.any():
        i, j = (int(k) for k in np.unravel_index(int(np.argmax(bad_s)), bad_s.shape))
        cand.append((i, j, float(sampled[i, j])))
    if bad_fd.any():
        i, j = (int(k) for k in np.unravel_index(int(np.argmax(bad_fd)), bad_fd.shape))
        cand.append((i, j, float(fd[i, j])))
    i, j, val = min(cand)
    name = rule.split("_")[1]
    return [ev.violation(rule, i, {"joint": j + 1, "value": val, "limit": float(lim[j])},
                         f"joint_{j + 1} {name} {abs(val):.4f} {unit} exceeds {lim[j]:.4f} {unit}")]


def _rule_joint_velocity(ev: _Evaluation) -> list[Violation]:
    return _derivative_limit("joint_velocity", ev.qd, ev.finite_differences()[0], ev.limits[2], "rad/s", ev)


def _rule_joint_acceleration(ev: _Evaluation) -> list[Violation]:
    return _derivative_limit("joint_acceleration", ev.qdd, ev.finite_differences()[1], ev.limits[3], "rad/s²", ev)


def _rule_joint_jerk(ev: _Evaluation) -> list[Violation]:
    return _derivative_limit("joint_jerk", None, ev.finite_differences()[2], ev.limits[4], "rad/s³", ev)


def _rule_consistency(ev: _Evaluation) -> list[Violation]:
    # trapezoid rule errors of an exact jerk-limited profile: |Δq/Δt − mean qd| ≤ j dt²/12,
    # |Δqd/Δt − mean qdd| ≤ j dt/4; anything beyond means a field disagrees with the others
    fd_v, fd_a, _ = ev.finite_differences()
    _, _, vmax, amax, jmax = ev.limits
    qd, qdd, dtc = ev.qd, ev.qdd, ev.dt[:, None]
    ev_ = np.abs(fd_v - 0.5 * (qd[1:] + qd[:-1])) - (jmax * dtc ** 2 / 12 + 1e-6 + 1e-9 * vmax)
    ea = np.abs(fd_a - 0.5 * (qdd[1:] + qdd[:-1])) - (jmax * dtc / 4 + 1e-6 + 1e-9 * amax)
    found = []
    for what, e in (("velocity", ev_), ("acceleration", ea)):
        if (e > 0).any():
            i, j = (int(k) for k in np.unravel_index(int(np.argmax(e > 0)), e.shape))
            found.append(ev.violation("consistency", i, {"joint": j + 1, "field": what, "excess": float(e[i, j])},
                                      f"joint_{j + 1}: sampled {what} disagrees with the positions by "
                                      f"{float(e[i, j]):.3g} beyond the allowed error"))
    return found


def _rule_workspace(ev: _Evaluation) -> list[Violation]:
    _, p, X, Y, Z = ev.geometry()
    gate, ws, tcp = ev.gate, ev.gate.config.zones.workspace, p[:, 7]
    out = -ws.signed_distance_xyz(X, Y, Z) < gate._sph_radius - 1e-12
    out_tcp = ws.signed_distance(tcp) > 0
    if not (out.any() or out_tcp.any()):
        return []
    i1 = int(np.argmax(out.any(axis=1))) if out.any() else ev.n
    i2 = int(np.argmax(out_tcp)) if out_tcp.any() else ev.n
    i = min(i1, i2)
    if i == i1:
        k = int(np.argmax(out[i]))
        body, where = gate._sph_name[k], np.array([X[i, k], Y[i, k], Z[i, k]])
    else:
        body, where = "tcp", tcp[i]
    return [ev.violation("workspace", i, {"body": body, "point_m": [float(x) for x in where]},
                         f"{body} leaves the workspace box at {np.round(where, 3).tolist()} m")]


def _rule_keep_out(ev: _Evaluation) -> list[Violation]:
    zones = ev.gate.config.zones
    if not zones.keep_out:
        return []
    _, _, X, Y, Z = ev.geometry()
    d, which = min_signed_distance_xyz(zones.keep_out, X, Y, Z)
    clearance = d - ev.gate._sph_radius
    ev.report.min_keep_out_clearance_m = float(clearance.min())
    bad = clearance < zones.keep_out_margin_m
    if not bad.any():
        return []
    i = int(np.argmax(bad.any(axis=1)))
    k = int(np.argmin(clearance[i]))
    body, zn = ev.gate._sph_name[k], zones.keep_out[int(which[i, k])].name
    return [ev.violation("keep_out", i, {"body": body, "zone": zn, "clearance_m": float(clearance[i, k]),
                                         "required_m": zones.keep_out_margin_m},
                         f"{body} {clearance[i, k]:.3f} m from keep-out {zn!r} "
                         f"(required {zones.keep_out_margin_m:.3f} m)")]


def _rule_standoff(ev: _Evaluation) -> list[Violation]:
    tree, skin_corr = ev.skin()
    if tree is None:
        return []
    zones = ev.gate.config.zones
    sX, sY, sZ, sr = ev.scanner_spheres()
    # only distances below the standoff matter exactly: a small search radius keeps the KD-tree
    # query cheap (farther points come back as inf)
    bound = zones.min_standoff_m + float(sr.max()) + skin_corr + 1e-6
    pts = np.stack([sX.ravel(), sY.ravel(), sZ.ravel()], axis=1)
    dist, _ = tree.query(pts, k=1, distance_upper_bound=bound)
    skin_d = dist.reshape(sX.shape) - sr - skin_corr
    ev.report.min_standoff_m = float(skin_d.min())
    bad = skin_d < zones.min_standoff_m
    if not bad.any():
        return []
    i = int(np.argmax(bad.any(axis=1)))
    return [ev.violation("standoff", i, {"distance_m": float(skin_d[i].min()), "min_m": zones.min_standoff_m},
                         f"scanner body {skin_d[i].min():.3f} m from the skin (minimum {zones.min_standoff_m:.3f} m)")]


def _rule_patient_speed(ev: _Evaluation) -> list[Violation]:
    gate, zones = ev.gate, ev.gate.config.zones
    R, p, _, _, _ = ev.geometry()
    tcp = p[:, 7]
    sX, sY, sZ, sr = ev.scanner_spheres()
    tree, _ = ev.skin()
    in_zone = np.zeros(ev.n, dtype=bool)
    if zones.patient:
        dz, _ = min_signed_distance_xyz(list(zones.patient), sX, sY, sZ)
        in_zone |= ((dz - sr) <= zones.patient_zone_distance_m).any(axis=1)
        dz_tcp, _ = min_signed_distance(list(zones.patient), tcp)
        in_zone |= dz_tcp <= zones.patient_zone_distance_m
    if tree is not None:
        # measured from the skin points' bounding box: never farther than from the points, so the
        # zone can only come out larger (stricter), never smaller
        skin_box = BoxZone(name="skin", lo=tuple(tree.mins - 1e-6), hi=tuple(tree.maxes + 1e-6))
        dz = skin_box.signed_distance_xyz(sX, sY, sZ) - sr
        in_zone |= (dz <= zones.patient_zone_distance_m).any(axis=1)
        in_zone |= skin_box.signed_distance(tcp) <= zones.patient_zone_distance_m
    if not in_zone.any():
        return []
    # the fastest point of a rigid box is one of its corners
    dt = ev.dt
    corners = R[:, 7] @ gate._scanner_corners_f.T + tcp[:, :, None]  # N×3×8
    dc = np.diff(corners, axis=0)
    v_body = np.sqrt((dc * dc).sum(axis=1)).max(axis=1) / dt
    v_tcp = np.linalg.norm(np.diff(tcp, axis=0), axis=1) / dt
    iz = in_zone[:-1] | in_zone[1:]
    ps = gate.config.patient_speed
    r_body = np.where(iz, v_body / ps.max_body_speed_m_s, 0.0)
    r_tcp = np.where(iz, v_tcp / ps.max_tcp_speed_m_s, 0.0)
    ratio = np.maximum(r_body, r_tcp)
    ev.report.max_patient_speed_ratio = float(ratio.max()) if len(ratio) else 0.0
    bad = ratio > 1.0 + 1e-9
    if not bad.any():
        return []
    i = int(np.argmax(bad))
    what, v, lim = (("tcp", v_tcp[i], ps.max_tcp_speed_m_s) if r_tcp[i] >= r_body[i]
                    else ("scanner_body", v_body[i], ps.max_body_speed_m_s))
    return [ev.violation("patient_speed", i, {"point": what, "speed_m_s": float(v), "limit_m_s": lim},
                         f"{what} at {v * 1000:.0f} mm/s in the patient zone (limit {lim * 1000:.0f} mm/s)")]


def _rule_collision(ev: _Evaluation) -> list[Violation]:
    gate = ev.gate
    ev.skin()  # the private collision copy holds the scanned cloud from here on
    qs, ts = gate.collision_samples(ev.trajectory)
    ev.report.collision_checks = len(qs)
    for qc, tc in zip(qs, ts):
        if gate.collision.in_collision(qc):
            pairs = gate.collision.check(qc).pairs
            i = int(np.searchsorted(ev.t, tc, side="right") - 1)
            return [Violation("collision", i, float(tc), {"pairs": pairs, "q_rad": [float(x) for x in qc]},
                              f"collision within {gate._collision_margin_m * 1000:.0f} mm margin: "
                              + ", ".join(f"{a}–{b}" for a, b in pairs[:4]))]
    return []


@dataclass(frozen=True)
class Rule:
    """One gate rule: ``name`` as reported in ``GateRejection.rule``; ``kind`` groups its time in
    ``GateReport.times_s``; an ``always`` rule runs whatever subset is asked for, and its violations
    end the evaluation (nothing else can be judged on a malformed trajectory)."""

    name: str
    check: Callable[[_Evaluation], list[Violation]]
    kind: str = "joint"
    always: bool = False


RULES: tuple[Rule, ...] = (
    Rule("structure", _rule_structure, always=True),
    Rule("start_pose", _rule_start_pose),
    Rule("start_at_rest", _rule_start_at_rest),
    Rule("end_at_rest", _rule_end_at_rest),
    Rule("joint_position", _rule_joint_position),
    Rule("joint_velocity", _rule_joint_velocity),
    Rule("joint_acceleration", _rule_joint_acceleration),
    Rule("joint_jerk", _rule_joint_jerk),
    Rule("consistency", _rule_consistency),
    Rule("workspace", _rule_workspace, kind="geometry"),
    Rule("keep_out", _rule_keep_out, kind="geometry"),
    Rule("standoff", _rule_standoff, kind="geometry"),
    Rule("patient_speed", _rule_patient_speed, kind="geometry"),
    Rule("collision", _rule_collision, kind="collision"),
)

# check_recovery: the same table with joint_position relaxed for the joints beyond the margin and the
# recovery speed added (tests/test_gate_recovery.py)
RECOVERY_RULES: tuple[Rule, ...] = tuple(
    r for rule in RULES for r in ((Rule("recovery_joint_position", _rule_recovery_joint_position),
                                   Rule("recovery_speed", _rule_recovery_speed))
                                  if rule.name == "joint_position" else (rule,)))
