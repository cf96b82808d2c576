import asyncio

import numpy as np
import pytest

from woundscan.core.config import StrictModel, load_toml
from woundscan.core.errors import ConfigError, DeviceTimeout, DeviceDisconnected
from woundscan.drivers.phoxi.convert import PHOXI_M_HALF, native_to_scanframe, scanframe_to_native, PhoxiNativeFrame
from woundscan.core.sensors import Scanner
from woundscan.core import transforms as tf
from pydantic import Field


class _Section(StrictModel):
    speed_scale: float = Field(0.5, ge=0.0, le=1.0)


class _Cfg(StrictModel):
    arm: _Section = _Section()


def test_config_error_names_field_value_and_range(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[arm]\nspeed_scale = 3.0\n")
    with pytest.raises(ConfigError) as e:
        load_toml(_Cfg, p)
    msg = str(e.value)
    assert "arm.speed_scale" in msg and "3.0" in msg and "less than or equal to 1" in msg


def test_config_unknown_key_and_missing_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[arm]\nspeed_scal = 0.3\n")
    with pytest.raises(ConfigError, match="arm.speed_scal: unknown setting"):
        load_toml(_Cfg, p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(_Cfg, tmp_path / "nope.toml")


def test_native_conversion_mm_to_m_and_invalid_to_nan():
    h, w = PHOXI_M_HALF.height, PHOXI_M_HALF.width
    pc = np.zeros((h, w, 3), np.float32)
    pc[10, 20] = (1.0, 2.0, 650.0)
    nm = np.zeros((h, w, 3), np.float32)
    nm[10, 20] = (0, 0, -2.0)
    native = PhoxiNativeFrame(pc, nm, np.ones((h, w), np.float32), np.full((h, w), 4095.0, np.float32))
    f = native_to_scanframe(native, PHOXI_M_HALF)
    assert f.valid.sum() == 1
    np.testing.assert_allclose(f.points[10, 20], (0.001, 0.002, 0.65), rtol=1e-6)
    np.testing.assert_allclose(f.normals[10, 20], (0, 0, -1))
    assert np.isnan(f.points[0, 0]).all() and f.confidence[0, 0] == 0
    back = scanframe_to_native(f)
    np.testing.assert_allclose(back.point_cloud_mm[10, 20], pc[10, 20], rtol=1e-6)


def test_look_at_is_optical_frame():
    T = tf.look_at([0, 0, 1], [0, 0, 0])
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    with pytest.raises(ValueError, match="last row"):
        tf.check_T(np.zeros((4, 4)), "T_x")


class _SlowScanner(Scanner):
    intrinsics = PHOXI_M_HALF

    async def _connect(self):
        pass

    async def _close(self):
        pass

    async def _scan(self):
        await asyncio.sleep(10)


async def test_scanner_timeout_names_device_and_operation():
    s = _SlowScanner("phoxi-test")
    with pytest.raises(DeviceDisconnected, match="phoxi-test: scan: not connected"):
        await s.scan()
    await s.connect()
    with pytest.raises(DeviceTimeout, match=r"phoxi-test: scan: no answer within 0.05 s"):
        await s.scan(timeout_s=0.05)
    await s.close()


async def test_a_call_cancelled_under_us_is_a_link_failure_but_our_own_cancellation_passes():
    """grpc.aio cancels pending calls when their channel closes (a lost link): that must surface as
    DeviceDisconnected, not cancel the caller's task; a real cancellation of the caller still does."""

    class _LinkDrop(_SlowScanner):
        async def _scan(self):
            fut = asyncio.get_running_loop().create_future()
            asyncio.get_running_loop().call_later(0.01, fut.cancel)  # the library cancels it
            return await fut

    s = _LinkDrop("phoxi-test")
    await s.connect()
    with pytest.raises(DeviceDisconnected, match="phoxi-test: scan: the call was cancelled by the link"):
        await s.scan(timeout_s=1.0)
    await s.close()
    slow = _SlowScanner("phoxi-slow")
    await slow.connect()
    task = asyncio.ensure_future(slow.scan(timeout_s=5.0))
    await asyncio.sleep(0.05)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await slow.close()
