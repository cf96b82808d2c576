"""The station's configuration file (TOML), one section per part, each validated by the model that
lives beside the code it configures. ``woundscan scan`` without ``--config`` uses these defaults,
which describe the simulated bedside bench.

Sections: ``[station]`` ``[arm]`` ``[scan]`` ``[motion]`` ``[kinematics]`` ``[safety]``
``[supervisor]`` ``[estop]`` ``[bus]`` ``[recorder]`` ``[detection]`` ``[planner]`` ``[model]``
``[convert]`` ``[sim]`` (present → simulated bench). See ``station.example.toml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from woundscan.acquisition.transport.bus import BusConfig
from woundscan.core.config import StrictModel, load_toml, validate
from woundscan.core.errors import ConfigError
from woundscan.acquisition.station.detection import DetectorConfig
from woundscan.acquisition.recording.recorder import RecorderConfig
from woundscan.acquisition.simbench.config import SimSection
from woundscan.drivers.kinova.kinematics import KinematicsConfig
from woundscan.drivers.kinova.link import ArmTlsConfig, parse_address
from woundscan.drivers.kinova.motion import MotionLimitsConfig
from woundscan.drivers.phoxi.config import PhoxiConfig
from woundscan.drivers.realsense.config import CameraConfig
from woundscan.nbv.convert import ConvertConfig
from woundscan.nbv.model import ModelConfig
from woundscan.nbv.planner import PlannerConfig
from woundscan.safety.estop import EstopConfig
from woundscan.safety.limits import SafetyConfig
from woundscan.safety.supervisor import SupervisorConfig

STATION_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"


class StationSection(StrictModel):
    name: str = Field("bench", pattern=STATION_PATTERN,
                      description="station name in Zenoh keys and file names — never a patient identifier")
    out_dir: Path = Field(Path("scans"), description="where scan bundles are written (one directory per scan)")
    safety_latch_file: Path | None = Field(None, description="where SAFE is latched across restarts (a crash "
                                           "mid-move starts SAFE). Default: <out_dir>/.safety-latch-<name>.json "
                                           "on a hardware station; off on the simulated bench, whose arm is new "
                                           "every run")
    nice: int | None = Field(-10, ge=-20, le=19, description="scheduling priority the daemon asks for at start "
                             "(its keep-alive, heartbeat and supervisor deadlines are tens of ms); needs root or "
                             "CAP_SYS_NICE, else it runs at the default with a warning. Compute workers run at +10")
    realtime_priority: int | None = Field(None, ge=1, le=99, description="SCHED_RR priority for the daemon (a "
                                          "dedicated station may want it; heavy compute runs in workers that "
                                          "drop back to time-sharing); none = time-shared at `nice`")


class ArmSection(StrictModel):
    address: str | None = Field(None, description="the arm server: unix:/run/woundscan/arm.sock on the station PC, "
                                                  "or HOST:PORT with [arm.tls]; empty on the simulated bench, "
                                                  "which launches its own (on a unix socket)")
    tls: ArmTlsConfig | None = Field(None, description="[arm.tls]: mutual TLS from the site PKI for a TCP address "
                                                       "(plain TCP is refused)")
    server_uid: int | None = Field(None, ge=0, le=2**31 - 1,
                                   description="unix socket: uid the arm server must run as (default: the daemon's "
                                               "own, the station user)")
    connect_timeout_s: float = Field(15.0, gt=0.0, le=300.0)
    state_rate_hz: float = Field(250.0, ge=10.0, le=1000.0, description="state stream rate asked of the server")
    state_max_age_s: float = Field(0.1, gt=0.0, le=2.0, description="a measured pose older than this is not used")
    settle_speed_rad_s: float = Field(0.005, gt=0.0, le=0.1, description="arm counts as at rest below this |dq|")
    settle_timeout_s: float = Field(2.0, gt=0.0, le=30.0)

    @model_validator(mode="after")
    def _closed_link(self) -> "ArmSection":
        if self.address:
            try:
                a = parse_address(self.address, "address")
            except ConfigError as e:
                raise ValueError(str(e)) from None
            if not a.is_unix and self.tls is None:
                raise ValueError(f"address {self.address}: plain TCP is refused (anyone who reaches it could move "
                                 "the arm); use unix:/run/woundscan/arm.sock on the station PC, or add [arm.tls] "
                                 "for mutual TLS")
        return self


class ScanSection(StrictModel):
    scan_timeout_s: float = Field(15.0, gt=0.0, le=120.0, description="one PhoXi acquisition, incl. transfer")
    capture_timeout_s: float = Field(5.0, gt=0.0, le=60.0, description="one vision-module RGB-D capture")
    capture_max_age_s: float = Field(0.5, gt=0.0, le=5.0)
    mask_inflate_px: int = Field(25, ge=0, le=300, description="detection mask dilation before it is projected "
                                                               "onto the scan (seed 000 §4.2.2)")
    voi_margin_m: float = Field(0.03, ge=0.0, le=0.3, description="volume of interest: margin around the wound")
    voi_depth_m: float = Field(0.06, gt=0.0, le=0.3, description="volume of interest: depth below the skin")
    live_cloud_stride: int = Field(4, ge=1, le=32, description="live scanner cloud: every n-th pixel per axis")
    live_model_voxel_m: float = Field(0.003, gt=0.0, le=0.05, description="live fused model voxel")
    max_joint_step_rad: float = Field(2.0, gt=0.1, le=6.3, description="views whose joint solution is further "
                                      "than this from the current pose (any joint) count as unreachable")


def _matrix4(v: Any, field: str) -> list[list[float]]:
    import numpy as np

    a = np.asarray(v, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{field} must be a 4×4 matrix of finite numbers (rows), got shape {a.shape}")
    R = a[:3, :3]
    if not np.allclose(a[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) < 0.999:
        raise ValueError(f"{field} is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
    if np.abs(a[:3, 3]).max() > 2.0:
        raise ValueError(f"{field}: translation {a[:3, 3].round(3).tolist()} m is beyond 2 m (mm instead of m?)")
    return a.tolist()


class CalibrationSection(StrictModel):
    """``[calibration]``: the station's mount transforms (metres). On a hardware station the
    scanner's hand-eye calibration is required: the safety gate models the scanner body from it,
    and the measurements depend on it. The vision module's intrinsics and depth-to-colour
    transform come from the arm service (Kortex), its mount from Kinova's published geometry unless
    given here."""

    T_flange_scanner: list[list[float]] | None = Field(None, description="PhoXi optical frame in the tool "
                                                       "flange frame (hand-eye calibration), 4×4 rows")
    T_flange_color: list[list[float]] | None = Field(None, description="vision-module colour frame in the flange "
                                                     "frame (default: Kinova's published mount)")

    @field_validator("T_flange_scanner", "T_flange_color")
    @classmethod
    def _rigid(cls, v, info):
        return None if v is None else _matrix4(v, info.field_name)


class DiagnosticsSection(StrictModel):
    """``[diagnostics]``: tools for the engineer hunting a problem on a station."""

    stall_trace_file: Path | None = Field(None, description="append every thread's stack here whenever the "
                                          "event loop stalls longer than stall_trace_after_s (faulthandler)")
    stall_trace_after_s: float = Field(0.04, ge=0.005, le=5.0, description="stall length that triggers a trace")
    bus_log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "INFO", description="records at or above this level go to the bus's log topic (the monitors' log tail), "
                            "whatever the console shows (-v)")


class WoundscanConfig(StrictModel):
    station: StationSection = StationSection()
    arm: ArmSection = ArmSection()
    scan: ScanSection = ScanSection()
    motion: MotionLimitsConfig = MotionLimitsConfig()
    kinematics: KinematicsConfig = KinematicsConfig()
    safety: SafetyConfig = SafetyConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    estop: EstopConfig | None = None
    bus: BusConfig = BusConfig()
    recorder: RecorderConfig = RecorderConfig()
    detection: DetectorConfig = DetectorConfig()
    planner: PlannerConfig = PlannerConfig()
    model: ModelConfig = ModelConfig()
    convert: ConvertConfig = ConvertConfig()
    sim: SimSection | None = None
    scanner: PhoxiConfig | None = Field(None, description="the real PhoXi M (mode = \"hardware\")")
    camera: CameraConfig | None = Field(None, description="the real vision module or USB RealSense")
    calibration: CalibrationSection = CalibrationSection()
    diagnostics: DiagnosticsSection = DiagnosticsSection()
    mode: Literal["sim", "hardware"] = Field("sim", description="sim: simulated bench; hardware: real devices")


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> WoundscanConfig:
    """Load ``path`` (or the simulated-bench defaults when None) and apply dotted-key overrides."""
    if path is None:
        data: dict[str, Any] = {"sim": {}}
        source = "defaults"
    else:
        data = load_toml(WoundscanConfig, path).model_dump(exclude_unset=True, mode="python")
        source = str(path)
    for key, value in (overrides or {}).items():
        d = data
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = value
    cfg = validate(WoundscanConfig, data, source)
    if cfg.mode == "sim" and cfg.sim is None:
        cfg = validate(WoundscanConfig, {**data, "sim": {}}, source)
    return cfg
