"""Data types every sensor driver produces, real or simulated.

SI units throughout (metres, seconds). Timestamps are ``time.time()`` seconds (wall clock, UTC)
taken at capture — for the simulators the moment the render used the world state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.core.transforms import check_T


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels. ``distortion`` is OpenCV's (k1, k2, p1, p2, k3), zeros if rectified."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraIntrinsics: size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"CameraIntrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same lens at another resolution (binning / stream mode)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.distortion,
        )

    def project(self, points_cam: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Project N×3 optical-frame points; returns (N×2 pixel coordinates, N depths). No distortion."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / z + self.cx
            v = self.fy * p[:, 1] / z + self.cy
        return np.column_stack([u, v]), z

    def pixel_rays(self) -> NDArray[np.float64]:
        """H×W×3 unit ray directions in the optical frame through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": list(self.distortion)}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraIntrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]),
                   float(d["cy"]), tuple(float(x) for x in d.get("distortion", (0, 0, 0, 0, 0))))


@dataclass
class ScanFrame:
    """One structured-light scan in the scanner's optical frame.

    ``points`` H×W×3 float32 metres, NaN where the device measured nothing. ``normals`` H×W×3
    float32 unit vectors (NaN where invalid), ``intensity`` H×W float32 (texture, 0..1),
    ``confidence`` H×W float32 (device units; higher is better, 0 where invalid).
    """

    points: NDArray[np.float32]
    normals: NDArray[np.float32]
    intensity: NDArray[np.float32]
    confidence: NDArray[np.float32]
    timestamp: float
    frame_id: int
    intrinsics: CameraIntrinsics
    device: str = "scanner"

    def __post_init__(self) -> None:
        h, w = self.points.shape[:2]
        if self.points.shape != (h, w, 3):
            raise ValueError(f"ScanFrame.points: expected HxWx3, got {self.points.shape}")
        for name in ("normals",):
            if getattr(self, name).shape != (h, w, 3):
                raise ValueError(f"ScanFrame.{name}: expected {(h, w, 3)}, got {getattr(self, name).shape}")
        for name in ("intensity", "confidence"):
            if getattr(self, name).shape != (h, w):
                raise ValueError(f"ScanFrame.{name}: expected {(h, w)}, got {getattr(self, name).shape}")
        if (self.intrinsics.width, self.intrinsics.height) != (w, h):
            raise ValueError(
                f"ScanFrame: intrinsics are {self.intrinsics.width}x{self.intrinsics.height} but points are {w}x{h}")

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.points[..., 2])

    def valid_points(self) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
        """(N×3 points, N×3 normals, N intensity) of the valid pixels, row-major order."""
        m = self.valid
        return self.points[m], self.normals[m], self.intensity[m]


@dataclass
class RgbdFrame:
    """A colour image and a depth image from the vision module, each with its own intrinsics and stamp.

    ``color`` H×W×3 uint8 RGB; ``depth`` h×w uint16 millimetres (0 = no data), as the device sends it.
    """

    color: NDArray[np.uint8]
    depth: NDArray[np.uint16]
    color_intrinsics: CameraIntrinsics
    depth_intrinsics: CameraIntrinsics
    color_timestamp: float
    depth_timestamp: float
    frame_id: int = 0
    device: str = "camera"

    def __post_init__(self) -> None:
        ci, di = self.color_intrinsics, self.depth_intrinsics
        if self.color.shape != (ci.height, ci.width, 3) or self.color.dtype != np.uint8:
            raise ValueError(f"RgbdFrame.color: expected uint8 {(ci.height, ci.width, 3)}, got "
                             f"{self.color.dtype} {self.color.shape}")
        if self.depth.shape != (di.height, di.width) or self.depth.dtype != np.uint16:
            raise ValueError(f"RgbdFrame.depth: expected uint16 {(di.height, di.width)}, got "
                             f"{self.depth.dtype} {self.depth.shape}")

    def depth_m(self) -> NDArray[np.float32]:
        """Depth in metres, NaN where the device reported 0."""
        d = self.depth.astype(np.float32) / 1000.0
        d[self.depth == 0] = np.nan
        return d


def _T_field(default: NDArray | None = None):
    return field(default_factory=lambda: np.eye(4) if default is None else default.copy())


@dataclass
class Calibration:
    """Extrinsics of the sensors on the flange, and the vision module's internal colour→depth offset.

    ``T_flange_scanner``: PhoXi optical frame in the flange frame (hand-eye calibration).
    ``T_flange_color``: vision-module colour optical frame in the flange frame.
    ``T_color_depth``: vision-module depth optical frame in its colour frame.
    """

    T_flange_scanner: NDArray[np.float64] = _T_field()
    T_flange_color: NDArray[np.float64] = _T_field()
    T_color_depth: NDArray[np.float64] = _T_field()
    color_intrinsics: CameraIntrinsics | None = None
    depth_intrinsics: CameraIntrinsics | None = None
    scanner_intrinsics: CameraIntrinsics | None = None

    def __post_init__(self) -> None:
        for name in ("T_flange_scanner", "T_flange_color", "T_color_depth"):
            setattr(self, name, check_T(getattr(self, name), f"Calibration.{name}"))

    @property
    def T_flange_depth(self) -> NDArray[np.float64]:
        return self.T_flange_color @ self.T_color_depth

    @property
    def T_scanner_color(self) -> NDArray[np.float64]:
        from woundscan.core.transforms import inv

        return inv(self.T_flange_scanner) @ self.T_flange_color

    def copy(self) -> "Calibration":
        return Calibration(self.T_flange_scanner.copy(), self.T_flange_color.copy(), self.T_color_depth.copy(),
                           self.color_intrinsics, self.depth_intrinsics, self.scanner_intrinsics)

    def to_dict(self) -> dict:
        d: dict = {k: getattr(self, k).tolist() for k in ("T_flange_scanner", "T_flange_color", "T_color_depth")}
        for k in ("color_intrinsics", "depth_intrinsics", "scanner_intrinsics"):
            v = getattr(self, k)
            d[k] = v.to_dict() if v is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        kw: dict[str, Any] = {k: np.asarray(d[k], dtype=np.float64)
                              for k in ("T_flange_scanner", "T_flange_color", "T_color_depth") if k in d}
        for k in ("color_intrinsics", "depth_intrinsics", "scanner_intrinsics"):
            if d.get(k):
                kw[k] = CameraIntrinsics.from_dict(d[k])
        return cls(**kw)


@dataclass(frozen=True)
class ArmFaultReport:
    """A fault or warning the arm reports: ``reason`` an arm.proto ReasonCode name, ``joint`` 0-based
    (-1 = the whole arm)."""

    reason: str
    joint: int
    text: str


@dataclass(frozen=True)
class ArmState:
    """One measured state of the arm: what a backend reads, what the arm server streams, what the
    client and the supervisor receive. Joints in rad (continuous joints not wrapped); ``arm_state``
    an arm.proto ArmState name. ``capture_time_s`` is the arm host's ``time.time()`` at the read
    (0 = unknown); ``backend_time_s`` the arm's own clock (sim time on the bench); ``receive_time_s``
    and ``sequence`` are set by the client. ``dq`` None = unknown (the supervisor estimates it)."""

    q: NDArray[np.float64]
    dq: NDArray[np.float64] | None = None
    tau: NDArray[np.float64] | None = None
    arm_state: str = "ARM_STATE_UNSPECIFIED"
    faults: tuple[ArmFaultReport, ...] = ()
    warnings: tuple[ArmFaultReport, ...] = ()
    executing: bool = False
    T_base_flange: NDArray[np.float64] | None = None  # if the backend measures it itself
    capture_time_s: float = 0.0
    backend_time_s: float = 0.0
    receive_time_s: float = 0.0
    sequence: int = 0
    q_commanded: NDArray[np.float64] | None = None  # where the arm was told to be, if the source knows

    @property
    def age_s(self) -> float:
        import time

        return time.time() - self.capture_time_s


# Published defaults (DESIGN.md "Hardware facts"): Gen3 vision module, default calibration.
VISION_COLOR_1280x720 = CameraIntrinsics(1280, 720, 1297.67, 1298.63, 620.91, 238.28)
VISION_DEPTH_480x270 = CameraIntrinsics(480, 270, 360.01, 360.01, 243.87, 137.92)

# PhoXi M calibration at full resolution. Photoneo publishes the sensor (2064x1544) and field of
# view; this camera matrix matches the M's ~ 0.72 x 0.55 m view at 650 mm. Real units report their
# own matrix (GenICam "CameraMatrix" / phoxi-api CalibrationSettings) and override this.
PHOXI_M_FULL = CameraIntrinsics(2064, 1544, 1860.0, 1860.0, 1031.5, 771.5)
PHOXI_M_HALF = PHOXI_M_FULL.scaled(1032, 772)
PHOXI_M_RANGE_M = (0.458, 1.118)
PHOXI_M_BEST_STANDOFF_M = 0.650
PHOXI_M_BASELINE_M = 0.350
# Projector optical centre in the scanner (camera) optical frame. The projector is toed in so its
# axis crosses the camera axis at the best standoff.
PHOXI_M_PROJECTOR_IN_SCANNER_M = (PHOXI_M_BASELINE_M, 0.0, 0.0)
# Projection angle (full angle, horizontal x vertical, degrees) Photoneo documents for the PhoXi
# family: 47.5 ± 1° x 36.0 ± 2°. The pattern is narrower than the camera's 58° x 45° view, so only the
# middle of the camera image is lit (measured) at all.
PHOXI_M_PROJECTOR_FOV_DEG = (47.5, 36.0)


def default_calibration() -> Calibration:
    """Nominal calibration of the bench station (what a real station has before hand-eye calibration).

    Scanner: the PhoXi M camera's optical frame 0.10 m in front of the flange, axis along the flange z,
    the camera 0.175 m to one side of the flange axis so the 0.35 m camera–projector bar is centred
    on the flange (the projector sits at +0.35 m along the scanner's x). Vision module colour frame
    from the ros2_kortex URDF (DESIGN.md); depth ≈ 27.5 mm beside colour.
    """
    from woundscan.core.transforms import from_xyz_rpy, make_T

    return Calibration(
        T_flange_scanner=make_T(None, (-0.175, 0.0, 0.10)),
        T_flange_color=from_xyz_rpy((0.0, 0.05639, -0.00305), (np.pi, np.pi, 0.0)),
        T_color_depth=make_T(None, (-0.0275, 0.0, 0.0)),
        color_intrinsics=VISION_COLOR_1280x720,
        depth_intrinsics=VISION_DEPTH_480x270,
        scanner_intrinsics=PHOXI_M_FULL,
    )
