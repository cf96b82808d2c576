"""The station file's ``[sim]`` section: its presence selects the simulated bench."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.mocks.phoxi_sim import PhoxiSimConfig
from woundscan.mocks.vision_sim import VisionSimConfig
from woundscan.mocks.world import SimErrorConfig


class SimSection(StrictModel):
    """``[sim]``: the simulated bench. Its presence selects the simulated devices."""

    scene: str = Field("seymour-stage3", min_length=1, description="built-in phantom name or a scene .ply path")
    seed: int = Field(0, ge=0, le=2**32 - 1)
    time_scale: float = Field(1.0, ge=0.05, le=50.0, description="sim seconds per wall second (arm and scans)")
    half_resolution: bool = Field(True, description="PhoXi 1032×772 (faster) instead of 2064×1544")
    errors: SimErrorConfig = SimErrorConfig()
    phoxi: PhoxiSimConfig = PhoxiSimConfig()
    vision: VisionSimConfig = VisionSimConfig()
    arm: dict[str, Any] = Field(default_factory=dict, description="[sim] section of the arm server "
                                                                  "(woundscan.mocks.arm_sim.ArmSimConfig)")
    arm_server: dict[str, Any] = Field(default_factory=dict, description="[server] section of the arm server "
                                                                         "(woundscan.drivers.kinova.server.ArmServerConfig)")
    start_offset_deg: float = Field(8.0, ge=0.0, le=30.0, description="how far the clinician's rough aim is off "
                                                                      "the wound normal at start")
    estop_device: bool = Field(True, description="simulate the serial e-stop/enabling device on a pty")
    device_realtime_priority: int | None = Field(10, ge=1, le=99, description="SCHED_RR priority of the processes "
                                                 "that stand in for hardware (arm server, e-stop device), which "
                                                 "on a real station are never late; none = time-shared")
