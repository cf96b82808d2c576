"""Keep-out volumes, the workspace box, the patient zone and the scanner-body model, with vectorised
signed distances (what the gate evaluates on every trajectory sample).

Everything is in the arm's base frame (z up), metres. Defaults follow the bench geometry
(DESIGN.md "Bench geometry"): the mattress top is z = −0.30 m, the mattress the box
x ∈ [0.15, 1.15], y ∈ [−1, 1], z ∈ [−0.50, −0.30]; the patient lies along y with the skin at the
wound 0.10–0.20 m above the mattress, so the patient body keep-out is the slab up to 0.25 m above
the mattress (a real station replaces it with boxes/cylinders fitted to the patient, or relies on
the scanned skin, which the gate also keeps the scanner away from).

Robot bodies are represented by covering spheres (centre + radius, every point of the body is
inside some sphere): sphere-vs-box and sphere-vs-cylinder distances are closed-form and vectorise
over thousands of samples, and the over-approximation only ever errs on the safe side.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from woundscan.core.config import StrictModel

Vec3 = tuple[float, float, float]


def _finite3(name: str, v) -> None:
    if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
        raise ValueError(f"{name}: must be 3 finite numbers, got {list(v)}")


class BoxZone(StrictModel):
    """A box in the base frame: ``lo``/``hi`` corners before the optional rotation ``yaw_rad`` about
    the vertical axis through its centre (a bed standing at an angle to the arm)."""

    kind: Literal["box"] = "box"
    name: str = Field("box", min_length=1)
    lo: Vec3
    hi: Vec3
    yaw_rad: float = Field(0.0, ge=-math.pi, le=math.pi)

    @model_validator(mode="after")
    def _check(self) -> "BoxZone":
        _finite3(f"{self.name}.lo", self.lo)
        _finite3(f"{self.name}.hi", self.hi)
        if any(a >= b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"{self.name}: lo {list(self.lo)} must be below hi {list(self.hi)} on every axis")
        return self

    def signed_distance(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance from points (…×3) to the box surface; negative inside (depth of penetration)."""
        p = np.asarray(p, dtype=np.float64)
        return self.signed_distance_xyz(p[..., 0], p[..., 1], p[..., 2])

    def signed_distance_xyz(self, x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64]
                            ) -> NDArray[np.float64]:
        """The same for coordinates given as three arrays (the gate's layout: no …×3 temporaries)."""
        lo, hi = self.lo, self.hi
        cx, cy, cz = ((a + b) / 2 for a, b in zip(lo, hi))
        hx, hy, hz = ((b - a) / 2 for a, b in zip(lo, hi))
        dx, dy = x - cx, y - cy
        if self.yaw_rad:
            cs, sn = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            dx, dy = dx * cs + dy * sn, dy * cs - dx * sn
        qx = np.abs(dx) - hx
        qy = np.abs(dy) - hy
        qz = np.abs(z - cz) - hz
        m = np.maximum(np.maximum(qx, qy), qz)
        np.maximum(qx, 0.0, out=qx)
        np.maximum(qy, 0.0, out=qy)
        np.maximum(qz, 0.0, out=qz)
        outside = np.sqrt(qx * qx + qy * qy + qz * qz)
        return outside + np.minimum(m, 0.0)

    def contains_sphere(self, centers: NDArray[np.float64], radii: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True where a sphere lies entirely inside the box (the workspace test)."""
        return -self.signed_distance(centers) >= radii


class CylinderZone(StrictModel):
    """A solid cylinder between two axis end points (a leg or torso lying on the bed, a pedestal)."""

    kind: Literal["cylinder"] = "cylinder"
    name: str = Field("cylinder", min_length=1)
    p0: Vec3
    p1: Vec3
    radius_m: float = Field(gt=0.0, le=2.0)

    @model_validator(mode="after")
    def _check(self) -> "CylinderZone":
        _finite3(f"{self.name}.p0", self.p0)
        _finite3(f"{self.name}.p1", self.p1)
        if np.linalg.norm(np.subtract(self.p1, self.p0)) < 1e-6:
            raise ValueError(f"{self.name}: p0 and p1 coincide")
        return self

    def signed_distance(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance from points (…×3) to the cylinder surface; negative inside."""
        p = np.asarray(p, dtype=np.float64)
        return self.signed_distance_xyz(p[..., 0], p[..., 1], p[..., 2])

    def signed_distance_xyz(self, x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64]
                            ) -> NDArray[np.float64]:
        p0, p1 = np.asarray(self.p0, dtype=np.float64), np.asarray(self.p1, dtype=np.float64)
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        ax, ay, az = axis / length
        c = (p0 + p1) / 2
        dx, dy, dz = x - c[0], y - c[1], z - c[2]
        t = dx * ax + dy * ay + dz * az
        r2 = np.maximum(dx * dx + dy * dy + dz * dz - t * t, 0.0)
        qa = np.abs(t) - length / 2
        qr = np.sqrt(r2) - self.radius_m
        m = np.maximum(qa, qr)
        outside = np.hypot(np.maximum(qa, 0.0), np.maximum(qr, 0.0))
        return outside + np.minimum(m, 0.0)


Zone = Annotated[Union[BoxZone, CylinderZone], Field(discriminator="kind")]

_MATTRESS_TOP_Z = -0.30


class ScannerBodyConfig(StrictModel):
    """The scanner housing as a box in the scanner (camera optical) frame, mount included.

    Default: PhoXi M bar ≈ 0.42 × 0.08 × 0.07 m spanning camera (x = 0) and projector (x = +0.35 m),
    centred on the flange axis, from the flange face (z = −0.10 m) to the lens (z = 0).
    """

    size_m: Vec3 = (0.42, 0.08, 0.10)
    center_m: Vec3 = (0.175, 0.0, -0.05)

    @model_validator(mode="after")
    def _check(self) -> "ScannerBodyConfig":
        _finite3("size_m", self.size_m)
        _finite3("center_m", self.center_m)
        if min(self.size_m) <= 0 or max(self.size_m) > 1.0:
            raise ValueError(f"size_m: each side must be in (0, 1] m, got {list(self.size_m)}")
        return self

    def corners(self) -> NDArray[np.float64]:
        """8×3 corners (scanner frame). The fastest point of a moving rigid box is always a corner."""
        c, h = np.asarray(self.center_m), np.asarray(self.size_m) / 2
        s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return c + s * h

    def covering_spheres(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(K×3 centres in the scanner frame, K radii): a row of spheres along the longest side that
        together contain the whole box. Each over-reaches the box by at most its radius minus the
        half thickness (≈ 3 cm for the default PhoXi M bar): conservative, never optimistic."""
        size = np.asarray(self.size_m)
        long_ax = int(np.argmax(size))
        cross = np.delete(size, long_ax)
        n = max(1, math.ceil(size[long_ax] / float(cross.min())))
        piece = size.copy()
        piece[long_ax] = size[long_ax] / n
        r = 0.5 * float(np.linalg.norm(piece))
        centres = np.tile(np.asarray(self.center_m, dtype=np.float64), (n, 1))
        offs = (np.arange(n) + 0.5) * piece[long_ax] - size[long_ax] / 2
        centres[:, long_ax] += offs
        return centres, np.full(n, r)


def _default_workspace() -> BoxZone:
    # beside and above the bed, never below the mattress top, within the Gen3's reach (~0.9 m)
    return BoxZone(name="workspace", lo=(-0.60, -0.95, _MATTRESS_TOP_Z), hi=(1.15, 0.95, 1.20))


def _default_bed() -> list[Zone]:
    return [BoxZone(name="mattress", lo=(0.15, -1.0, -0.50), hi=(1.15, 1.0, _MATTRESS_TOP_Z))]


def _default_patient() -> list[Zone]:
    return [BoxZone(name="patient_body", lo=(0.15, -1.0, _MATTRESS_TOP_Z), hi=(1.15, 1.0, _MATTRESS_TOP_Z + 0.25))]


def _default_fixtures() -> list[Zone]:
    # the pedestal the arm stands on: everything below the base plate except the base itself
    return [CylinderZone(name="pedestal", p0=(0.0, 0.0, -0.90), p1=(0.0, 0.0, -0.06), radius_m=0.12)]


class ZonesConfig(StrictModel):
    """Where the arm and scanner may be, and how close they may come to the patient."""

    workspace: BoxZone = Field(default_factory=_default_workspace,
                               description="Every robot and scanner point must stay inside this box.")
    bed: list[Zone] = Field(default_factory=_default_bed, description="Bed keep-out volumes.")
    patient: list[Zone] = Field(default_factory=_default_patient,
                                description="Patient-body keep-out volumes (also define the patient zone).")
    fixtures: list[Zone] = Field(default_factory=_default_fixtures,
                                 description="Other fixed keep-out volumes (pedestal, monitors, walls).")
    keep_out_margin_m: float = Field(0.03, ge=0.0, le=0.5,
                                     description="Required clearance from every keep-out volume.")
    min_standoff_m: float = Field(0.40, ge=0.10, le=1.5,
                                  description="Scanner body never closer than this to the skin / scanned cloud.")
    patient_zone_distance_m: float = Field(
        0.75, ge=0.0, le=3.0,
        description="The patient zone: within this distance of a patient volume or skin point. Inside it "
                    "the reduced speed limits apply.")
    scanner_body: ScannerBodyConfig = ScannerBodyConfig()

    @property
    def keep_out(self) -> list[BoxZone | CylinderZone]:
        return [*self.bed, *self.patient, *self.fixtures]

    def tightened(self, margin_m: float) -> "ZonesConfig":
        """These zones with ``margin_m`` more standoff, keep-out clearance and workspace clearance
        (``SafetyConfig.tightened``)."""
        ws = self.workspace
        lo = tuple(v + margin_m for v in ws.lo)
        hi = tuple(v - margin_m for v in ws.hi)
        return self.model_copy(update={
            "workspace": ws.model_copy(update={"lo": lo, "hi": hi}),
            "keep_out_margin_m": self.keep_out_margin_m + margin_m,
            "min_standoff_m": self.min_standoff_m + margin_m})


def min_signed_distance(zones: list[BoxZone | CylinderZone], points: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(distance, zone index) of the nearest zone for every point (…×3). +inf / -1 without zones."""
    p = np.asarray(points, dtype=np.float64)
    return min_signed_distance_xyz(zones, p[..., 0], p[..., 1], p[..., 2])


def min_signed_distance_xyz(zones: list[BoxZone | CylinderZone], x: NDArray[np.float64], y: NDArray[np.float64],
                            z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    best = np.full(np.shape(x), np.inf)
    which = np.full(np.shape(x), -1, dtype=np.int64)
    for k, zone in enumerate(zones):
        d = zone.signed_distance_xyz(x, y, z)
        closer = d < best
        best[closer] = d[closer]
        which[closer] = k
    return best, which
