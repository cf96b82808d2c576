"""Collision model of the Gen3 with its scanner, the bed, the patient and the scanned surface (coal).

One Pinocchio ``GeometryModel`` holds the arm's link shapes (from ``gen3.urdf``), the scanner bar
and its mount (from the calibration's ``T_flange_scanner``), the environment primitives and, once
set, an octree of the scanned cloud; Pinocchio runs coal over the pair list in C++.

Pairs checked: link–link for links that are not adjacent in the chain (the allowed-collision
matrix is "same or neighbouring joint"), and every moving shape against every environment shape.

Distances are only computed where they are cheap: robot to primitive obstacles with coal, and the
scanner-to-skin standoff with a KD-tree of the skin points (a coarse nearest-neighbour pre-filter
from points sampled on the scanner body, then the exact box distance for the few poses that are
near; octree distance queries take tens of ms, DESIGN.md "Library facts").

``ViewIK`` combines view IK, limits, collisions and the standoff rule into the planner's
``woundscan.nbv.types.ViewReachability``.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Iterable, Literal, Sequence

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from pydantic import Field
from scipy.spatial import cKDTree

from woundscan.core.config import StrictModel
from woundscan.drivers.kinova.kinematics import DOF, Gen3Kinematics, IKResult
from woundscan.core.transforms import apply, check_T, inv, make_T

ShapeKind = Literal["box", "cylinder", "sphere"]

# PhoXi M body: a bar spanning camera and projector (Photoneo datasheet ≈ 416 × 77 × 68 mm).
SCANNER_BAR_SIZE_M = (0.42, 0.08, 0.07)
# Where the camera sits along the bar: the bar's centre is half a baseline toward the projector.
SCANNER_BAR_CENTRE_IN_SCANNER_M = (0.175, 0.0, -0.035)
SCANNER_MOUNT_SIDE_M = 0.08


@dataclass(frozen=True)
class Obstacle:
    """A static shape in the base frame. ``size``: box full extents (x, y, z); cylinder (radius,
    length along its z); sphere (radius,). ``T_base_obstacle`` places its centre."""

    name: str
    kind: ShapeKind
    size: tuple[float, ...]
    T_base_obstacle: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        n = {"box": 3, "cylinder": 2, "sphere": 1}.get(self.kind)
        if n is None:
            raise ValueError(f"Obstacle {self.name!r}: unknown kind {self.kind!r}")
        size = tuple(float(s) for s in self.size)
        if len(size) != n or not all(math.isfinite(s) and s > 0 for s in size):
            raise ValueError(f"Obstacle {self.name!r}: {self.kind} needs {n} positive sizes, got {self.size}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "T_base_obstacle", check_T(self.T_base_obstacle, f"Obstacle {self.name!r}"))

    @classmethod
    def box_from_bounds(cls, name: str, lo: ArrayLike, hi: ArrayLike) -> "Obstacle":
        """Axis-aligned box between corners ``lo`` and ``hi`` (base frame)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return cls(name, "box", tuple(hi - lo), make_T(None, (lo + hi) / 2))

    def geometry(self) -> coal.CollisionGeometry:
        if self.kind == "box":
            return coal.Box(*self.size)
        if self.kind == "cylinder":
            return coal.Cylinder(self.size[0], self.size[1])
        return coal.Sphere(self.size[0])

    def signed_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Distance of base-frame points to the shape's surface, negative inside."""
        p = apply(inv(self.T_base_obstacle), np.atleast_2d(np.asarray(points, float)))
        if self.kind == "sphere":
            return np.linalg.norm(p, axis=1) - self.size[0]
        if self.kind == "box":
            h = np.asarray(self.size) / 2
        else:
            h = np.array([self.size[0], self.size[1] / 2])
            p = np.column_stack([np.linalg.norm(p[:, :2], axis=1), np.abs(p[:, 2])])
        d = np.abs(p) - h
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
        inside = np.minimum(d.max(axis=1), 0.0)
        return outside + inside

    def contains(self, points: ArrayLike, margin_m: float = 0.0) -> NDArray[np.bool_]:
        return self.signed_distance(points) < margin_m


def bench_obstacles() -> list[Obstacle]:
    """The simulated bench (shared bench geometry): mattress, the pedestal under the base, the floor."""
    return [
        Obstacle.box_from_bounds("mattress", (0.15, -1.0, -0.50), (1.15, 1.0, -0.30)),
        # pedestal column below the base plate; its top stays clear of the base link's own shape
        Obstacle("pedestal", "cylinder", (0.10, 0.895), make_T(None, (0.0, 0.0, -0.4525))),
        Obstacle.box_from_bounds("floor", (-2.0, -2.0, -1.0), (2.0, 2.0, -0.90)),
    ]


class CollisionConfig(StrictModel):
    """Collision model settings."""

    env_margin_m: float = Field(
        0.01, ge=0.0, le=0.2, description="Robot shapes closer than this to an obstacle or the scanned cloud collide.")
    self_margin_m: float = Field(0.0, ge=0.0, le=0.05, description="Security margin between arm links.")
    cloud_resolution_m: float = Field(
        0.01, ge=0.002, le=0.1, description="Octree leaf size for the scanned cloud.")
    standoff_sample_spacing_m: float = Field(
        0.03, ge=0.005, le=0.1,
        description="Spacing of the points sampled on the scanner body for the standoff pre-filter (a coarse "
                    "KD-tree test that clears far-away poses; close ones get the exact distance).")


@dataclass(frozen=True)
class _Geometry:
    version: int
    model: pin.GeometryModel
    margins: list[float]
    env_pair_ids: list[int]
    n_robot: int


@dataclass
class CollisionReport:
    in_collision: bool
    pairs: list[tuple[str, str]]


@dataclass
class Clearance:
    distance_m: float  # negative = penetration (coal's signed distance for primitives)
    robot: str
    obstacle: str


class CollisionModel:
    """Self and environment collision of the Gen3 + scanner. Thread-safe for queries."""

    def __init__(self, kinematics: Gen3Kinematics, env: Iterable[Obstacle] = (),
                 config: CollisionConfig | None = None) -> None:
        self.kin = kinematics
        self.config = config or CollisionConfig()
        self._env: list[Obstacle] = list(env)
        names = [o.name for o in self._env]
        if len(set(names)) != len(names):
            raise ValueError(f"CollisionModel: obstacle names must be unique, got {names}")
        self._cloud: coal.OcTree | None = None
        self._cloud_points = 0
        self._skin_tree: cKDTree | None = None
        self._lock = threading.Lock()
        self._tls = threading.local()
        self._version = 0
        self._build()

    # ------------------------------------------------------------------ building
    @property
    def obstacles(self) -> list[Obstacle]:
        return list(self._env)

    def set_env(self, env: Iterable[Obstacle]) -> None:
        self._env = list(env)
        self._build()

    def set_cloud(self, points: ArrayLike, resolution_m: float | None = None) -> None:
        """Make the scanned surface (N×3, base frame) an obstacle, as an octree of ``resolution_m`` leaves."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        p = p[np.isfinite(p).all(axis=1)]
        res = self.config.cloud_resolution_m if resolution_m is None else float(resolution_m)
        if not (res > 0):
            raise ValueError(f"set_cloud: resolution_m must be positive, got {res}")
        self._cloud = coal.makeOctree(p, res) if len(p) else None
        self._cloud_points = len(p)
        self._build()

    def clear_cloud(self) -> None:
        self._cloud = None
        self._cloud_points = 0
        self._build()

    def set_skin_points(self, points: ArrayLike | None) -> None:
        """Skin points (N×3, base frame) for the scanner standoff rule; None clears them."""
        if points is None:
            self._skin_tree = None
            return
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        self._skin_tree = cKDTree(p) if len(p) else None

    def _tool_objects(self) -> list[tuple[str, coal.CollisionGeometry, NDArray[np.float64]]]:
        """Scanner bar and mount, placed in the flange frame from the current calibration."""
        T_fs = self.kin.T_flange_scanner
        T_f_bar = T_fs @ make_T(None, SCANNER_BAR_CENTRE_IN_SCANNER_M)
        out = [("scanner_body", coal.Box(*SCANNER_BAR_SIZE_M), T_f_bar)]
        # the mount bridges the flange face and the bar's back, if there is a gap
        back = T_fs @ np.array([0.0, 0.0, -SCANNER_BAR_SIZE_M[2], 1.0])
        gap = float(back[2])
        if gap > 0.005:
            s = SCANNER_MOUNT_SIDE_M
            out.append(("scanner_mount", coal.Box(s, s, gap), make_T(None, (0.0, 0.0, gap / 2))))
        return out

    def _build(self) -> None:
        kin = self.kin
        model = kin.model
        gm = pin.buildGeomFromUrdfString(model, kin.urdf_text, pin.GeometryType.COLLISION)
        # readable pair names: the link; a link's extra shapes get their own names
        seen: dict[str, int] = {}
        for go in gm.geometryObjects:
            link = model.frames[go.parentFrame].name
            k = seen.get(link, 0)
            seen[link] = k + 1
            go.name = link if k == 0 else ("vision_module" if link == "bracelet_link" else f"{link}_{k}")
        fl = model.frames[kin.flange_id]
        for name, geom, T_f in self._tool_objects():
            placement = fl.placement * pin.SE3(T_f[:3, :3].copy(), T_f[:3, 3].copy())
            gm.addGeometryObject(pin.GeometryObject(name, fl.parentJoint, kin.flange_id, placement, geom))
        n_robot = gm.ngeoms
        env_ids = []
        for ob in self._env:
            T = ob.T_base_obstacle
            env_ids.append(gm.addGeometryObject(
                pin.GeometryObject(ob.name, 0, 0, pin.SE3(T[:3, :3].copy(), T[:3, 3].copy()), ob.geometry())))
        cloud_id = None
        if self._cloud is not None:
            cloud_id = gm.addGeometryObject(pin.GeometryObject("cloud", 0, 0, pin.SE3.Identity(), self._cloud))
        objs = gm.geometryObjects
        self_pairs, env_pairs, cloud_pairs = [], [], []
        for i in range(n_robot):
            for j in range(i + 1, n_robot):
                if abs(objs[i].parentJoint - objs[j].parentJoint) > 1:
                    self_pairs.append((i, j))
        for i in range(n_robot):
            if objs[i].parentJoint == 0:  # the base is bolted to the pedestal
                continue
            env_pairs.extend((i, e) for e in env_ids)
            if cloud_id is not None:
                cloud_pairs.append((i, cloud_id))
        for i, j in self_pairs + env_pairs + cloud_pairs:
            gm.addCollisionPair(pin.CollisionPair(i, j))
        margins = ([self.config.self_margin_m] * len(self_pairs)
                   + [self.config.env_margin_m] * (len(env_pairs) + len(cloud_pairs)))
        bar_samples = _box_surface_samples(SCANNER_BAR_SIZE_M, self.config.standoff_sample_spacing_m)
        with self._lock:
            self._version += 1
            # one snapshot swapped in whole, so a query in another thread never mixes two builds
            self._geo = _Geometry(self._version, gm, margins, list(range(len(self_pairs),
                                                                          len(self_pairs) + len(env_pairs))),
                                  n_robot)
            self._tool_version = kin.tool_version
            self._bar_samples = bar_samples
            # no point of a face is farther than this from its nearest sample
            self._sample_gap_m = self.config.standoff_sample_spacing_m / math.sqrt(2.0)

    @property
    def geom_model(self) -> pin.GeometryModel:
        return self._geo.model

    def _state(self) -> tuple["_Geometry", pin.Data, pin.GeometryData]:
        if self._tool_version != self.kin.tool_version:
            self._build()
        geo = self._geo
        st = getattr(self._tls, "state", None)
        if st is None or st[0] is not geo:
            gd = geo.model.createData()
            for k, m in enumerate(geo.margins):
                gd.collisionRequests[k].security_margin = m
                gd.collisionRequests[k].enable_contact = False
            st = (geo, self.kin.model.createData(), gd)
            self._tls.state = st
        return st

    @property
    def pair_names(self) -> list[tuple[str, str]]:
        gm = self._geo.model
        o = gm.geometryObjects
        return [(o[p.first].name, o[p.second].name) for p in gm.collisionPairs]

    @property
    def robot_shape_names(self) -> list[str]:
        geo = self._geo
        return [geo.model.geometryObjects[i].name for i in range(geo.n_robot)]

    # ------------------------------------------------------------------ queries
    def in_collision(self, q: ArrayLike) -> bool:
        """True if any checked pair collides (stops at the first)."""
        geo, d, gd = self._state()
        return bool(pin.computeCollisions(self.kin.model, d, geo.model, gd, self.kin.model_q(q), True))

    def check(self, q: ArrayLike) -> CollisionReport:
        """Every colliding pair by shape name."""
        geo, d, gd = self._state()
        gm = geo.model
        hit = pin.computeCollisions(self.kin.model, d, gm, gd, self.kin.model_q(q), False)
        pairs: list[tuple[str, str]] = []
        if hit:
            o = gm.geometryObjects
            for k, cr in enumerate(gd.collisionResults):
                if cr.isCollision():
                    p = gm.collisionPairs[k]
                    pairs.append((o[p.first].name, o[p.second].name))
        return CollisionReport(bool(hit), pairs)

    def min_distance_to_env(self, q: ArrayLike) -> Clearance:
        """Smallest distance between a moving shape and an environment primitive (not the cloud)."""
        geo, d, gd = self._state()
        if not geo.env_pair_ids:
            return Clearance(math.inf, "", "")
        gm = geo.model
        pin.forwardKinematics(self.kin.model, d, self.kin.model_q(q))
        pin.updateGeometryPlacements(self.kin.model, d, gm, gd)
        best, best_k = math.inf, -1
        for k in geo.env_pair_ids:
            r = pin.computeDistance(gm, gd, k)
            if r.min_distance < best:
                best, best_k = r.min_distance, k
        p = gm.collisionPairs[best_k]
        o = gm.geometryObjects
        return Clearance(float(best), o[p.first].name, o[p.second].name)

    def scanner_body_points(self, q: ArrayLike) -> NDArray[np.float64]:
        """Points sampled on the scanner bar's surface, base frame."""
        T_bar = self.kin.fk_frame(q, "scanner") @ make_T(None, SCANNER_BAR_CENTRE_IN_SCANNER_M)
        return apply(T_bar, self._bar_samples)

    def scanner_standoff_m(self, q: ArrayLike, limit_m: float | None = None) -> float:
        """Distance from the scanner body (its box) to the nearest skin point; inf if there is no skin.

        With ``limit_m`` the answer is exact below the limit and ``inf`` at or above it, which is
        all a threshold rule needs: a KD-tree query of coarse samples on the body first clears
        poses that are far from every skin point; only near ones get the exact box distance.
        """
        tree = self._skin_tree
        if tree is None:
            return math.inf
        T_bar = self.kin.fk_frame(q, "scanner") @ make_T(None, SCANNER_BAR_CENTRE_IN_SCANNER_M)
        half = np.asarray(SCANNER_BAR_SIZE_M) / 2
        half_diag = float(np.linalg.norm(half))
        if limit_m is None:
            idx = None
        else:
            dist, _ = tree.query(apply(T_bar, self._bar_samples), k=1,
                                 distance_upper_bound=limit_m + self._sample_gap_m)
            if not np.isfinite(dist).any():  # every body point is beyond limit + sampling gap
                return math.inf
            idx = tree.query_ball_point(T_bar[:3, 3], limit_m + half_diag)
            if not idx:
                return math.inf
        pts = tree.data if idx is None else tree.data[idx]
        local = (pts - T_bar[:3, 3]) @ T_bar[:3, :3]
        d = float(np.sqrt(np.min(np.sum(np.maximum(np.abs(local) - half, 0.0) ** 2, axis=1))))
        if limit_m is not None and d >= limit_m:
            return math.inf
        return d


def _box_surface_samples(size: Sequence[float], spacing: float) -> NDArray[np.float64]:
    """Grid points on the six faces of a box centred at the origin; no face point is farther than
    spacing/√2 from a sample."""
    h = np.asarray(size, dtype=np.float64) / 2
    axes = [np.linspace(-h[i], h[i], max(2, int(math.ceil(2 * h[i] / spacing)) + 1)) for i in range(3)]
    pts = []
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        U, V = np.meshgrid(axes[u], axes[v], indexing="ij")
        for sgn in (-1.0, 1.0):
            P = np.empty((U.size, 3))
            P[:, ax] = sgn * h[ax]
            P[:, u] = U.ravel()
            P[:, v] = V.ravel()
            pts.append(P)
    return np.unique(np.round(np.vstack(pts), 12), axis=0)


# ---------------------------------------------------------------------- view reachability
class ViewIKConfig(StrictModel):
    """Reachability of scanner views."""

    min_standoff_m: float = Field(
        0.40, ge=0.05, le=1.5, description="The scanner body never comes closer than this to skin points.")


@dataclass
class ViewSolution:
    """Outcome of one reachability query; ``reason`` says why it failed ("" on success)."""

    q: NDArray[np.float64] | None
    reason: str
    ik: IKResult | None = None


class ViewIK:
    """``woundscan.nbv.types.ViewReachability`` over the Gen3 model: IK + limits + collisions + skin standoff."""

    def __init__(self, kinematics: Gen3Kinematics, collision: CollisionModel | None = None,
                 config: ViewIKConfig | None = None, skin_points: ArrayLike | None = None) -> None:
        self.kin = kinematics
        self.collision = collision if collision is not None else CollisionModel(kinematics)
        self.config = config or ViewIKConfig()
        self._skin: NDArray[np.float64] | None = None
        if skin_points is not None:
            self.set_skin_points(skin_points)

    def set_skin_points(self, points: ArrayLike | None) -> None:
        self.collision.set_skin_points(points)
        self._skin = None if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)

    @property
    def skin_points(self) -> NDArray[np.float64] | None:
        return self._skin

    def acceptable(self, q: ArrayLike) -> str:
        """"" if ``q`` is within limits, collision-free and keeps the standoff; else the reason."""
        q = np.asarray(q, dtype=np.float64)
        bad = self.kin.limits.violations(q)
        if bad:
            j, v = bad[0]
            return f"joint_{j + 1} = {v:.4f} rad outside its limits"
        if self.collision.in_collision(q):
            return "collision"
        sd = self.collision.scanner_standoff_m(q, limit_m=self.config.min_standoff_m)
        if sd < self.config.min_standoff_m:
            return f"scanner {sd:.3f} m from skin (minimum {self.config.min_standoff_m:.3f} m)"
        return ""

    def solve_detailed(self, T_base_scanner: ArrayLike, q_seed: ArrayLike | None = None,
                       extra_seeds: Sequence[ArrayLike] = ()) -> ViewSolution:
        T = np.asarray(T_base_scanner, dtype=np.float64)
        p = T[:3, 3]
        # cheap rejections before any IK: the optical centre is on the scanner's front face
        for ob in self.collision.obstacles:
            if ob.contains(p, self.collision.config.env_margin_m)[0]:
                return ViewSolution(None, f"target inside obstacle {ob.name!r}")
        tree = self.collision._skin_tree
        if tree is not None:
            dc, _ = tree.query(p, k=1)
            if dc < self.config.min_standoff_m:
                return ViewSolution(None, f"target {dc:.3f} m from skin (minimum {self.config.min_standoff_m:.3f} m)")
        rejected: list[str] = []

        def accept(q: NDArray[np.float64]) -> bool:
            why = self.acceptable(q)
            if why:
                rejected.append(why)
            return not why

        res = self.kin.solve_view(T, q_seed, accept=accept, extra_seeds=extra_seeds)
        if res.success:
            return ViewSolution(res.q, "", res)
        if rejected:
            return ViewSolution(None, f"every IK solution rejected ({rejected[-1]})", res)
        return ViewSolution(None, f"no IK solution (best {res.pos_err_m * 1e3:.1f} mm, "
                                  f"{math.degrees(res.axis_err_rad):.2f} deg)", res)

    def solve(self, T_base_scanner: NDArray[np.float64], q_seed: NDArray[np.float64] | None = None
              ) -> NDArray[np.float64] | None:
        return self.solve_detailed(T_base_scanner, q_seed).q

    def solve_many(self, targets: Sequence[ArrayLike], q_seed: ArrayLike | None = None
                   ) -> list[NDArray[np.float64] | None]:
        """Solve a batch; each success also seeds the next query (hypotheses cluster around one wound)."""
        out: list[NDArray[np.float64] | None] = []
        last_ok: NDArray[np.float64] | None = None
        for T in targets:
            q = self.solve_detailed(T, q_seed, () if last_ok is None else (last_ok,)).q
            out.append(q)
            if q is not None:
                last_ok = q
        return out


__all__ = ["Obstacle", "bench_obstacles", "CollisionConfig", "CollisionModel", "CollisionReport", "Clearance",
           "ViewIK", "ViewIKConfig", "ViewSolution", "DOF"]
