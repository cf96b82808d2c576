"""Rigid transforms as 4x4 float64 arrays named ``T_a_b`` (maps points from frame b to frame a)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation


def make_T(R: ArrayLike | None = None, t: ArrayLike | None = None) -> NDArray[np.float64]:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def inv(T: ArrayLike) -> NDArray[np.float64]:
    """Inverse of a rigid transform (cheaper and better conditioned than np.linalg.inv)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def apply(T: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Transform N×3 points (or one 3-vector) by T."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def rotate(T: ArrayLike, vectors: ArrayLike) -> NDArray[np.float64]:
    """Rotate N×3 direction vectors (normals) by the rotation part of T."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(vectors, dtype=np.float64) @ T[:3, :3].T


def from_xyz_rpy(xyz: ArrayLike, rpy: ArrayLike) -> NDArray[np.float64]:
    """URDF convention: fixed-axis roll, pitch, yaw (R = Rz(y) Ry(p) Rx(r))."""
    return make_T(Rotation.from_euler("xyz", rpy).as_matrix(), xyz)


def look_at(eye: ArrayLike, target: ArrayLike, up_hint: ArrayLike = (0.0, 0.0, 1.0)) -> NDArray[np.float64]:
    """``T_base_optical`` of an optical frame (z forward, x right, y down) at ``eye`` looking at ``target``.

    ``up_hint`` only fixes the free roll about the optical axis; if it is parallel to the axis
    another hint is used so the result is always a proper rotation.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(z)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    up = np.asarray(up_hint, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.99 * np.linalg.norm(up):
        up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    # image "down" (y) points against the up hint
    x = np.cross(-up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), eye)


def pose_error(T_a: ArrayLike, T_b: ArrayLike) -> tuple[float, float]:
    """(translation distance in m, rotation angle in rad) between two poses."""
    T_a = np.asarray(T_a, dtype=np.float64)
    T_b = np.asarray(T_b, dtype=np.float64)
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    R = T_a[:3, :3].T @ T_b[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return dt, ang


def perturb(T: ArrayLike, translation_m: float, rotation_rad: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """T composed with a random rigid error of exactly the given magnitudes (for calibration-error injection)."""
    d = rng.normal(size=3)
    d *= translation_m / max(float(np.linalg.norm(d)), 1e-12)
    a = rng.normal(size=3)
    a *= rotation_rad / max(float(np.linalg.norm(a)), 1e-12)
    E = make_T(Rotation.from_rotvec(a).as_matrix(), d)
    return np.asarray(T, dtype=np.float64) @ E


def check_T(T: ArrayLike, name: str = "T") -> NDArray[np.float64]:
    """Validate a 4×4 rigid transform; raise ValueError naming ``name`` if it is not one."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation part is not orthonormal with det +1")
    return T
