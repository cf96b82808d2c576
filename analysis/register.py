"""Rigid registration of two bundles on the periwound skin (issue 20: visits and merges).

The wound changes between visits (it heals), so the alignment uses the skin around it only: the
points labelled skin (0) farther than ``wound_clear_mm`` from any wound point of *either* cloud.
Candidates for the start: the robot/base pose as it is (identity: the patient did not move — the
prior "where valid"), Open3D FPFH + RANSAC global registration of the skin, and the wound frames
matched (plane, axis, rim centre). Each candidate is refined by point-to-plane ICP with a Tukey
robust kernel (coarse to fine); the one with the lowest robust residual wins. A skin patch that is
nearly a cylinder cannot fix the translation along its axis: such a weak direction (from the
point-to-plane normal matrix) is reported, and taken from the wound's rim centre when
``pin_weak_axis`` (the wound contracts about its centre as it heals).

All in millimetres inside; ``T`` maps the moving bundle's base frame (m) into the fixed one's (m).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.analysis.bundle_io import BundleData
from woundscan.analysis.errors import AnalysisError


@dataclass(frozen=True)
class RegisterParams:
    wound_clear_mm: float = 4.0  # skin this close to a wound point is left out (the rim moves as it heals)
    skin_radius_mm: float = 60.0  # periwound skin out to this distance from the wound
    voxel_mm: float = 3.0  # for the global step
    fpfh_radius_mm: float = 15.0
    ransac_max_corr_mm: float = 4.0
    icp_schedule_mm: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    tukey_k_mm: float = 1.0
    inlier_mm: float = 1.5
    max_rms_mm: float = 0.6  # a same-wound pair's skin agrees to this (robust RMS of inliers)
    min_fitness: float = 0.6  # share of moving skin points with a fixed skin point within inlier_mm
    weak_ratio: float = 0.03  # translation eigenvalue ratio below which a direction is unconstrained


@dataclass
class Registration:
    T: NDArray[np.float64]  # 4×4, moving base frame → fixed base frame (metres)
    rms_mm: float  # RMS of point-to-plane distances of the inlier skin points
    median_mm: float  # median nearest distance of all moving skin points
    fitness: float
    start: str  # which start won
    weak_axes: list[list[float]]
    pinned: bool
    candidates: list[dict[str, Any]] = field(default_factory=list)
    n_skin: tuple[int, int] = (0, 0)

    def summary(self) -> dict[str, Any]:
        return {"T_fixed_moving": self.T.tolist(), "skin_rms_mm": self.rms_mm if np.isfinite(self.rms_mm) else None, "skin_median_mm": self.median_mm,
                "skin_fitness": self.fitness, "start": self.start, "weak_translation_axes": self.weak_axes,
                "weak_axis_pinned_by_wound_centre": self.pinned, "skin_points": list(self.n_skin),
                "candidates": self.candidates}


def _pcd(p: NDArray, n: NDArray | None = None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(p, dtype=np.float64)))
    if n is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(n, dtype=np.float64))
    return pc


def skin_mask(data: BundleData, prm: RegisterParams, other_wound_mm: NDArray | None = None) -> NDArray[np.bool_]:
    """Skin points of ``data`` clear of its wound (and of ``other_wound_mm``, already in its frame)."""
    from scipy.spatial import cKDTree

    p = data.points * 1e3
    wound = p[data.wound_label >= 1]
    d, _ = cKDTree(wound).query(p)
    ok = (data.wound_label == 0) & (d > prm.wound_clear_mm) & (d < prm.skin_radius_mm)
    if other_wound_mm is not None and len(other_wound_mm):
        d2, _ = cKDTree(other_wound_mm).query(p)
        ok &= d2 > prm.wound_clear_mm
    return ok


def _normals(p: NDArray, n: NDArray | None):
    import open3d as o3d

    pc = _pcd(p, n)
    if n is None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0, max_nn=30))
    return pc


def _icp(src, tgt, T0: NDArray, prm: RegisterParams) -> NDArray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = T0
    for d in prm.icp_schedule_mm:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=max(prm.tukey_k_mm, d / 2)))
        T = reg.registration_icp(src, tgt, d, T, est, reg.ICPConvergenceCriteria(max_iteration=40)).transformation
    return np.asarray(T)


def _score(src_p: NDArray, tgt_p: NDArray, tgt_n: NDArray, T: NDArray, prm: RegisterParams
           ) -> tuple[float, float, float, NDArray, NDArray]:
    from scipy.spatial import cKDTree

    q = src_p @ T[:3, :3].T + T[:3, 3]
    d, i = cKDTree(tgt_p).query(q)
    inl = d < prm.inlier_mm
    r = np.einsum("ij,ij->i", q - tgt_p[i], tgt_n[i])
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
    return rms, float(np.median(d)), float(inl.mean()), q[inl], tgt_n[i[inl]]


def _frame_T(fa: tuple[NDArray, NDArray, NDArray], fb: tuple[NDArray, NDArray, NDArray]) -> list[NDArray]:
    """Transforms taking wound frame b (centre, normal, axis) onto a (both axis signs)."""
    out = []
    for s in (1.0, -1.0):
        def basis(f, sign):
            c, n, e1 = f
            e1 = sign * (e1 - (e1 @ n) * n)
            e1 /= np.linalg.norm(e1)
            return c, np.column_stack([e1, np.cross(n, e1), n])
        ca, Ba = basis(fa, 1.0)
        cb, Bb = basis(fb, s)
        R = Ba @ Bb.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ca - R @ cb
        out.append(T)
    return out


def register(fixed: BundleData, moving: BundleData, prm: RegisterParams | None = None, *,
             frames: tuple[tuple[NDArray, NDArray, NDArray], tuple[NDArray, NDArray, NDArray]] | None = None,
             pin_weak_axis: bool = False, use_prior: bool = True) -> Registration:
    """Align ``moving`` onto ``fixed`` on the periwound skin. ``frames``: each bundle's wound frame
    (rim centre mm, skin normal, length axis), base frame — a start and the weak-axis pin."""
    import open3d as o3d

    prm = prm or RegisterParams()
    reg = o3d.pipelines.registration
    fp, mp = fixed.points * 1e3, moving.points * 1e3
    fm, mm = skin_mask(fixed, prm), skin_mask(moving, prm)
    if fm.sum() < 200 or mm.sum() < 200:
        raise AnalysisError(f"registration: too little periwound skin ({int(fm.sum())} and {int(mm.sum())} points "
                            f"{prm.wound_clear_mm:g}-{prm.skin_radius_mm:g} mm from the wound) to align the two scans")
    tgt = _normals(fp[fm], None if fixed.normals is None else fixed.normals[fm])
    src = _normals(mp[mm], None if moving.normals is None else moving.normals[mm])
    tgt_p, tgt_n = np.asarray(tgt.points), np.asarray(tgt.normals)
    src_p = np.asarray(src.points)

    starts: list[tuple[str, NDArray]] = []
    if use_prior:
        starts.append(("robot pose (identity)", np.eye(4)))
    if frames is not None:
        for k, T in enumerate(_frame_T(frames[0], frames[1])):
            starts.append((f"wound frames ({'+' if k == 0 else '-'} axis)", T))
    # FPFH + RANSAC on the downsampled skin
    sd, td = src.voxel_down_sample(prm.voxel_mm), tgt.voxel_down_sample(prm.voxel_mm)
    feat = o3d.pipelines.registration.compute_fpfh_feature
    kp = o3d.geometry.KDTreeSearchParamHybrid(radius=prm.fpfh_radius_mm, max_nn=100)
    sf, tf = feat(sd, kp), feat(td, kp)  # type: ignore[call-arg]
    o3d.utility.random.seed(0)
    g = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, False, prm.ransac_max_corr_mm, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(prm.ransac_max_corr_mm)],
        reg.RANSACConvergenceCriteria(50000, 0.999))
    starts.append(("FPFH + RANSAC", np.asarray(g.transformation)))

    cands = []
    best = None
    for name, T0 in starts:
        T = _icp(src, tgt, T0, prm)
        rms, med, fit, _, _ = _score(src_p, tgt_p, tgt_n, T, prm)
        cands.append({"start": name, "skin_rms_mm": rms if np.isfinite(rms) else None, "skin_median_mm": med,
                      "skin_fitness": fit})
        key = (med if fit > 0.3 else np.inf, rms)
        if best is None or key < best[0]:
            best = (key, name, T)
    assert best is not None
    _, start, T = best
    # second pass: leave out the skin of the moving scan that lies where the fixed scan's wound is
    # (healed skin over an old wound) and vice versa, then refine
    fw = fp[fixed.wound_label >= 1]
    Tinv = np.linalg.inv(T)
    mm2 = skin_mask(moving, prm, fw @ Tinv[:3, :3].T + Tinv[:3, 3])
    fm2 = skin_mask(fixed, prm, mp[moving.wound_label >= 1] @ T[:3, :3].T + T[:3, 3])
    if mm2.sum() > 200 and fm2.sum() > 200:
        tgt = _normals(fp[fm2], None if fixed.normals is None else fixed.normals[fm2])
        src = _normals(mp[mm2], None if moving.normals is None else moving.normals[mm2])
        tgt_p, tgt_n, src_p = np.asarray(tgt.points), np.asarray(tgt.normals), np.asarray(src.points)
        T = _icp(src, tgt, T, replace(prm, icp_schedule_mm=prm.icp_schedule_mm[-2:]))
    rms, med, fit, q_in, n_in = _score(src_p, tgt_p, tgt_n, T, prm)
    # weak translation directions of the point-to-plane problem
    weak: list[list[float]] = []
    pinned = False
    if len(n_in) > 10:
        H = n_in.T @ n_in
        w, V = np.linalg.eigh(H)
        for k in range(3):
            if w[k] < prm.weak_ratio * w[-1]:
                weak.append(V[:, k].tolist())
    if weak and pin_weak_axis and frames is not None:
        cf, cm = frames[0][0], frames[1][0]
        delta = cf - (T[:3, :3] @ cm + T[:3, 3])
        for d in weak:
            dv = np.asarray(d)
            T[:3, 3] += dv * float(dv @ delta)
        pinned = True
        rms, med, fit, _, _ = _score(src_p, tgt_p, tgt_n, T, prm)
    Tm = T.copy()
    Tm[:3, 3] /= 1e3
    return Registration(Tm, rms, med, fit, start, weak, pinned, cands, (int(fm.sum()), int(mm.sum())))


def check_same_wound(r: Registration, prm: RegisterParams | None = None, what: str = "the two scans") -> None:
    prm = prm or RegisterParams()
    if r.rms_mm > prm.max_rms_mm or r.fitness < prm.min_fitness:
        rms = (f"disagrees by {r.rms_mm:.2f} mm RMS (limit {prm.max_rms_mm:g} mm)" if np.isfinite(r.rms_mm)
               else "has no inlier at all")
        raise AnalysisError(
            f"{what} do not show the same wound's surroundings: after registration the periwound skin "
            f"{rms}, {r.fitness:.0%} of it within {prm.inlier_mm:g} mm (need {prm.min_fitness:.0%}), median "
            f"distance {r.median_mm:.2f} mm")
