"""The simulated sensors render in a child process, like real devices that compute on their own.

Open3D's ray casting holds the GIL for the whole call (hundreds of milliseconds for a PhoXi frame),
so rendering in a thread of the daemon would stall its event loop — the supervisor would (rightly)
stop the arm for loop lag. ``ProcessPhoxiSim`` and ``ProcessVisionSim`` are the same simulators
with only ``render`` moved: the device logic (timing, failure injection, truth sync, conversion)
stays in the daemon's process, the physics runs in a spawned worker that builds the identical
world (same scene, same seeded calibration errors) once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from woundscan.drivers.priority import in_spawned_child

if in_spawned_child():
    # A spawned worker: give up the daemon's raised priority before the heavy imports below
    # (Open3D, Pinocchio: seconds of CPU that would otherwise compete with the daemon's loop).
    from woundscan.drivers.priority import lower_priority

    lower_priority()

from woundscan.drivers.phoxi.convert import PhoxiNativeFrame
from woundscan.core.types import RgbdFrame
from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
from woundscan.mocks.scene import Scene
from woundscan.mocks.vision_sim import VisionModuleSim, VisionSimConfig
from woundscan.mocks.world import SimErrorConfig, SimWorld, WorldPose, make_world

_W: dict[str, Any] = {}


def _init(*args) -> None:
    from woundscan.drivers.priority import leave_stop_signals_to_the_daemon

    leave_stop_signals_to_the_daemon()  # the daemon that owns this renderer handles them and closes it
    # A failure here (a bad scene, say) is kept and raised by the first call, so the parent gets the
    # error itself — not a broken pool and a worker traceback on the user's terminal.
    try:
        _build(*args)
    except Exception as e:
        _W["init_error"] = e


def _world_ready() -> None:
    if "init_error" in _W:
        raise _W["init_error"]


def _build(scene_ref: "str | Scene", seed: int, errors: SimErrorConfig, phoxi: PhoxiSimConfig,
           vision: VisionSimConfig, calib_nominal) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    # Below the daemon and the arm server: on a loaded host the safety-relevant processes (state
    # stream, keep-alives, supervisor) must get the CPU first; heavy compute only gets slower.
    # Absolute, not relative: the daemon that spawned this runs at a raised priority.
    from woundscan.drivers.priority import lower_priority

    lower_priority()
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.mocks.phantoms import resolve_scene

    # the bench passes the scene it built (3.7 MB, pickled in milliseconds; building it takes seconds)
    scene = scene_ref if isinstance(scene_ref, Scene) else resolve_scene(scene_ref, seed)
    kin = Gen3Kinematics(calibration=calib_nominal)
    world = make_world(scene, errors, seed=seed, calib_nominal=calib_nominal, fk=kin.fk)
    _W["world"] = world
    _W["phoxi"] = PhoxiSim(world, phoxi, seed=seed)
    _W["vision"] = VisionModuleSim(world, vision, seed=seed)


def _render_scan(pose: WorldPose, timestamp: float) -> PhoxiNativeFrame:
    _world_ready()
    return _W["phoxi"].render(pose, timestamp)


def _render_rgbd(pose: WorldPose, color_ts: float, depth_ts: float) -> RgbdFrame:
    _world_ready()
    return _W["vision"].render(pose, color_ts, depth_ts)


def _ping() -> int:
    _world_ready()
    return os.getpid()


class SensorProcess:
    """One spawned worker rendering both simulated sensors of one bench."""

    def __init__(self, scene_ref: "str | Scene", seed: int, errors: SimErrorConfig, phoxi: PhoxiSimConfig,
                 vision: VisionSimConfig, calib_nominal) -> None:
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=_init,
                                         initargs=(scene_ref, seed, errors, phoxi, vision, calib_nominal))
        self.pid: int | None = None

    def start(self, timeout_s: float = 120.0) -> "SensorProcess":
        self.pid = self._pool.submit(_ping).result(timeout=timeout_s)
        return self

    def render_scan(self, pose: WorldPose, timestamp: float) -> PhoxiNativeFrame:
        # called from the simulator's render thread: blocking here releases the GIL while we wait
        return self._pool.submit(_render_scan, pose, timestamp).result()

    def render_rgbd(self, pose: WorldPose, color_ts: float, depth_ts: float) -> RgbdFrame:
        return self._pool.submit(_render_rgbd, pose, color_ts, depth_ts).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class ProcessPhoxiSim(PhoxiSim):
    def __init__(self, world: SimWorld, renderer: SensorProcess, config: PhoxiSimConfig | None = None,
                 name: str = "phoxi-sim", seed: int | None = None) -> None:
        super().__init__(world, config, name=name, seed=seed)
        self._renderer = renderer

    def render(self, pose: WorldPose | None = None, timestamp: float | None = None) -> PhoxiNativeFrame:
        import time

        pose = pose or self.world.snapshot()
        return self._renderer.render_scan(pose, time.time() if timestamp is None else timestamp)


class ProcessVisionSim(VisionModuleSim):
    def __init__(self, world: SimWorld, renderer: SensorProcess, config: VisionSimConfig | None = None,
                 name: str = "vision-sim", seed: int | None = None) -> None:
        super().__init__(world, config, name=name, seed=seed)
        self._renderer = renderer

    def render(self, pose: WorldPose | None = None, color_timestamp: float | None = None,
               depth_timestamp: float | None = None) -> RgbdFrame:
        import time

        pose = pose or self.world.snapshot()
        now = time.time()
        return self._renderer.render_rgbd(pose, now if color_timestamp is None else color_timestamp,
                                          now if depth_timestamp is None else depth_timestamp)
