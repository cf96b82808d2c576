"""Wiring of the simulated bedside bench: what ``woundscan scan --sim`` launches.

The bench is assembled from the same parts a real station has, with simulators behind the
device interfaces: the arm server runs as its own process (``woundscan arm-server --backend sim``)
and is reached over gRPC on an owner-only unix socket exactly like the Kortex bridge, with the
gate's workspace box as its own ``[server.workspace]`` check; the PhoXi and vision-module simulators
render from a ``SimWorld`` that pulls the arm's *true* joint state from the server's sim-only
``SimTruth`` service before each render; the e-stop device simulator speaks the serial protocol
on a pseudo-terminal. The daemon itself only sees measured joints and the nominal calibration.

This module is the only place outside ``tests/`` that imports ``mocks``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np

from woundscan.acquisition.settings import WoundscanConfig
from woundscan.core.errors import ConfigError, WoundscanError
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.mocks.pb import sim_truth_pb2_grpc as sim_pb_grpc
from woundscan.drivers.kinova.collision import CollisionModel
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.drivers.kinova.launcher import ArmServerProcess
from woundscan.drivers.kinova.link import open_channel
from woundscan.core.transforms import look_at
from woundscan.core.types import Calibration, default_calibration
from woundscan.mocks.phantoms import resolve_scene
from woundscan.mocks.phoxi_sim import PhoxiSim
from woundscan.mocks.scene import Scene
from woundscan.mocks.sensor_process import ProcessPhoxiSim, ProcessVisionSim, SensorProcess
from woundscan.mocks.vision_sim import VisionModuleSim
from woundscan.mocks.world import SimWorld, make_world
from woundscan.safety.estop import EstopConfig
from woundscan.safety.gate import TrajectoryGate

log = logging.getLogger(__name__)

# Kinova's "Home" position of the Gen3 7-DoF (degrees 0, 15, 180, 230, 0, 55, 90)
HOME_RAD = np.radians([0.0, 15.0, 180.0, 230.0 - 360.0, 0.0, 55.0, 90.0])


class BenchError(WoundscanError):
    """The simulated bench could not be set up (scene, arm server, start pose)."""


@dataclass
class BenchDevices:
    arm_address: str
    scanner: PhoxiSim
    camera: VisionModuleSim
    estop_config: EstopConfig | None
    world: SimWorld
    scene: Scene
    calibration: Calibration  # nominal: what the daemon is told
    q_start: np.ndarray


def wound_normal(scene: Scene) -> np.ndarray:
    n = scene.ground_truth.get("wound_normal_base")
    if n is None:
        return np.array([0.0, 0.0, 1.0])
    n = np.asarray(n, dtype=np.float64)
    return n / np.linalg.norm(n)


def clinician_start_pose(kin: Gen3Kinematics, scene: Scene, standoff_m: float, offset_deg: float,
                         rng: np.random.Generator, collision: CollisionModel | None = None) -> np.ndarray:
    """The one manual step of seed 001: the clinician aims the end effector roughly at the wound.

    We model "roughly" as the vision module's colour camera looking at the scene's start point from
    about the scanner's standoff, tilted ``offset_deg`` off the skin normal in a random direction.
    """
    target = np.asarray(scene.start_look_at, dtype=np.float64)
    n = wound_normal(scene)
    tries = []
    for k in range(24):
        a = rng.normal(size=3)
        a -= a.dot(n) * n
        a /= np.linalg.norm(a)
        ang = math.radians(offset_deg) * (1.0 if k < 12 else 0.5)
        d = n * math.cos(ang) + a * math.sin(ang)
        T = look_at(target + d * standoff_m, target, up_hint=(1.0, 0.0, 0.0))
        # a pose a person can put the arm in: inside the limits and free of (self-)collision
        # seeded from the arm's home pose: a person moves the arm from there, elbow up, without
        # flipping the wrist (a random IK branch would put the scanner bar next to the shoulder)
        res = kin.solve_view(T, HOME_RAD, frame="color",
                             accept=None if collision is None else (lambda q: not collision.in_collision(q)))
        if res.success:
            return res.q
        tries.append(res)
    raise BenchError(f"scene {scene.name!r}: no arm pose aims the vision module at start_look_at "
                     f"{target.round(3).tolist()} (is the scene within the arm's reach? see DESIGN.md bench geometry)")


class SimBench:
    """Owns the simulated devices and the arm-server process for one run."""

    def __init__(self, cfg: WoundscanConfig, workdir: Path) -> None:
        if cfg.sim is None:
            raise ConfigError("the simulated bench needs a [sim] section")
        self.cfg = cfg
        self.sim = cfg.sim
        self.workdir = Path(workdir)
        self.server: ArmServerProcess | None = None
        self.estop: subprocess.Popen | None = None
        self._truth_channel: grpc.aio.Channel | None = None
        self.truth: sim_pb_grpc.SimTruthStub | None = None
        self.devices: BenchDevices | None = None
        self.renderer: SensorProcess | None = None

    async def start(self) -> BenchDevices:
        """Start the bench's device processes — sensor renderer, arm server, e-stop device — at once.

        Each spends seconds importing and building before it answers (the renderer ~9 s, the arm
        server ~2 s here); started one after the other they were most of a scan's start-up. If
        one fails, the others are still waited for, so ``close()`` stops every process that came up.
        """
        sim = self.sim
        nominal = default_calibration()
        duration_factor = 1.0 / sim.time_scale  # the sims' time_scale multiplies durations
        phoxi_cfg = sim.phoxi.model_copy(update={"resolution": "half" if sim.half_resolution else sim.phoxi.resolution,
                                                 "time_scale": sim.phoxi.time_scale * duration_factor})
        vision_cfg = sim.vision.model_copy(update={"time_scale": sim.vision.time_scale * duration_factor})

        async def renderer(scene) -> None:
            # the physics runs in its own process (Open3D ray casting holds the GIL); it gets the
            # scene built here (pickled in milliseconds), so the whole bench sees one phantom
            self.renderer = SensorProcess(scene, sim.seed, sim.errors, phoxi_cfg, vision_cfg, nominal)
            await asyncio.to_thread(self.renderer.start)

        async def estop_device() -> str | None:
            if not sim.estop_device:
                return None
            # its own process, like the real device: a heartbeat thread inside the daemon would
            # share the daemon's GIL and hide (or fake) the very stalls the heartbeat detects
            return await asyncio.to_thread(self._start_estop_device)

        self.workdir.mkdir(parents=True, exist_ok=True)
        scene = await asyncio.to_thread(resolve_scene, sim.scene, sim.seed)
        started = [asyncio.create_task(renderer(scene)), asyncio.create_task(estop_device())]
        try:
            kin = Gen3Kinematics(calibration=nominal, config=self.cfg.kinematics)
            rng = np.random.default_rng(sim.seed)
            # the gate's collision model: the station's keep-out zones with the gate's margins
            collision = TrajectoryGate(self.cfg.safety, kin, CollisionModel(kin)).collision
            q_start = await asyncio.to_thread(clinician_start_pose, kin, scene, 0.60, sim.start_offset_deg, rng,
                                              collision)
            if self.cfg.arm.address:
                # an arm server someone else runs (e.g. `woundscan arm-server --backend sim` on the bench PC)
                address = self.cfg.arm.address
            else:
                address = await self._launch_arm_server(q_start)
        finally:
            # on success and on failure alike: nothing is left starting when this returns or raises
            results = await asyncio.gather(*started, return_exceptions=True)
        for r in results:
            if isinstance(r, BaseException):
                raise r
        _, port = results
        self._truth_channel = open_channel(address, self.cfg.arm.tls)
        self.truth = sim_pb_grpc.SimTruthStub(self._truth_channel)
        world = make_world(scene, sim.errors, seed=sim.seed, calib_nominal=nominal, fk=kin.fk)
        world.set_truth_source(self._true_q)
        scanner = ProcessPhoxiSim(world, self.renderer, phoxi_cfg, seed=sim.seed)
        camera = ProcessVisionSim(world, self.renderer, vision_cfg, seed=sim.seed)
        estop_cfg = None
        if port is not None:
            base = self.cfg.estop.model_dump() if self.cfg.estop else {}
            estop_cfg = EstopConfig(**{**base, "port": port})
        # What the daemon is told: the nominal mounts, or the station's own hand-eye calibration (e.g.
        # from `woundscan calibrate`). The simulated truth stays nominal ∘ injected error either way.
        told = nominal
        if self.cfg.calibration.T_flange_scanner is not None:
            told = nominal.copy()
            told.T_flange_scanner = np.array(self.cfg.calibration.T_flange_scanner, dtype=np.float64)
        self.devices = BenchDevices(address, scanner, camera, estop_cfg, world, scene, told, q_start)
        return self.devices

    async def _launch_arm_server(self, q_start: np.ndarray) -> str:
        sim = self.sim
        arm_cfg = self.workdir / "arm-server.toml"
        arm_section = {"initial_positions_rad": [float(x) for x in q_start], **sim.arm}
        text = "[sim]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in arm_section.items())
        server = dict(sim.arm_server)
        workspace = server.pop("workspace", None) or self._server_workspace()
        text += "[server]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in server.items())
        text += "[server.workspace]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in workspace.items())
        arm_cfg.write_text(text)
        self.server = ArmServerProcess(backend="sim", time_scale=sim.time_scale, seed=sim.seed, config=arm_cfg,
                                       log_path=self.workdir / "arm-server.log",
                                       realtime_priority=sim.device_realtime_priority, exit_with_parent=True)
        try:
            address = await asyncio.to_thread(self.server.start, 60.0)
        except WoundscanError:
            raise
        except Exception as e:
            raise BenchError(f"arm server did not start: {e}\n{self.server.log_text()[-2000:]}") from e

        return address

    def _server_workspace(self) -> dict[str, list[float]]:
        """The gate's workspace box (axis-aligned around its yaw) for the arm server's own check: the
        station's config, passed on, so a trajectory that bypasses the daemon still stays above the bed."""
        ws = self.cfg.safety.zones.workspace
        lo, hi = np.asarray(ws.lo, dtype=np.float64), np.asarray(ws.hi, dtype=np.float64)
        c, h = (lo + hi) / 2, (hi - lo) / 2
        ca, sa = abs(math.cos(ws.yaw_rad)), abs(math.sin(ws.yaw_rad))
        ext = np.array([ca * h[0] + sa * h[1], sa * h[0] + ca * h[1], h[2]])
        return {"min_m": (c - ext).tolist(), "max_m": (c + ext).tolist()}

    def _start_estop_device(self) -> str:
        link = self.workdir / "estop-tty"
        # one above the arm server: SCHED_RR peers share a CPU in 100 ms slices, and a busy arm
        # server at the same priority made the heartbeat ~95 ms late here
        rt = [] if self.sim.device_realtime_priority is None else [
            "--realtime-priority", str(min(99, self.sim.device_realtime_priority + 1))]
        self.estop = subprocess.Popen([sys.executable, "-m", "woundscan.mocks.estop_sim", "--managed", "--link", str(link), *rt],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        line = self.estop.stdout.readline().strip()
        if not line.startswith("PORT "):
            self.estop.kill()
            raise BenchError(f"e-stop device simulator did not start (said {line!r})")
        return str(link)

    def estop_command(self, command: str) -> str:
        """Fault injection on the simulated e-stop device: press, release, silence, resume, corrupt N, …"""
        if self.estop is None or self.estop.poll() is not None:
            raise BenchError("the simulated e-stop device is not running")
        self.estop.stdin.write(command + "\n")
        self.estop.stdin.flush()
        return self.estop.stdout.readline().strip()

    async def _true_q(self) -> np.ndarray:
        assert self.truth is not None
        st = await self.truth.GetTrueState(sim_pb.TrueStateRequest(), timeout=2.0)
        return np.asarray(st.positions_rad, dtype=np.float64)

    async def close(self) -> None:
        if self._truth_channel is not None:
            await self._truth_channel.close()
            self._truth_channel = None
        if self.server is not None:
            await asyncio.to_thread(self.server.close)
            self.server = None
        if self.estop is not None:
            proc, self.estop = self.estop, None
            try:
                proc.stdin.write("quit\n")
                proc.stdin.flush()
                await asyncio.to_thread(proc.wait, 5.0)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                await asyncio.to_thread(proc.wait)
        if self.renderer is not None:
            await asyncio.to_thread(self.renderer.close)
            self.renderer = None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise ConfigError(f"[sim.arm]: cannot write {v!r} to the arm server's config")


def default_workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="woundscan-bench-"))
