"""Where the vision module's intrinsics and colour→depth extrinsics come from.

In order of preference: a ``Calibration`` (or the arm service's ``VisionCalibration``, i.e. Kortex
VisionConfig via ``ArmClient.camera_calibration()``) handed to ``make_camera``; a calibration file
named in the config; the published defaults (``woundscan.core.types.default_calibration``).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.core.errors import ConfigError
from woundscan.core.types import Calibration, CameraIntrinsics, default_calibration


def load_calibration_file(path: str | Path) -> Calibration:
    """A JSON or TOML file in ``Calibration.to_dict()`` layout; missing keys keep the defaults.

    At least one of ``color_intrinsics``, ``depth_intrinsics``, ``T_color_depth`` must be present
    (a file with none of them is almost certainly the wrong file).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: calibration file does not exist") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read calibration file: {e.strerror}") from None
    try:
        data: dict[str, Any] = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'}: {e}") from None
    keys = ("color_intrinsics", "depth_intrinsics", "T_color_depth", "T_flange_color", "T_flange_scanner")
    if not isinstance(data, dict) or not any(k in data for k in keys):
        raise ConfigError(f"{p}: calibration file has none of {', '.join(keys)}")
    base = default_calibration().to_dict()
    base.update({k: v for k, v in data.items() if k in keys or k == "scanner_intrinsics"})
    unknown = sorted(set(data) - set(keys) - {"scanner_intrinsics"})
    if unknown:
        raise ConfigError(f"{p}: unknown calibration key(s) {', '.join(unknown)}")
    try:
        return Calibration.from_dict(base)
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{p}: invalid calibration: {e}") from None


def resolve_calibration(calibration: Any = None, path: str | Path | None = None) -> Calibration:
    """A ``Calibration`` from an explicit object, else ``path``, else the published defaults.

    Accepts ``Calibration`` or anything shaped like the arm service's ``VisionCalibration``
    (attributes ``color``, ``depth`` intrinsics and ``T_color_depth``).
    """
    if isinstance(calibration, Calibration):
        return calibration
    if calibration is not None:
        color, depth = getattr(calibration, "color", None), getattr(calibration, "depth", None)
        if not isinstance(color, CameraIntrinsics) or not isinstance(depth, CameraIntrinsics):
            raise TypeError(f"calibration must be a Calibration or a VisionCalibration, got {type(calibration).__name__}")
        cal = default_calibration()
        cal.color_intrinsics, cal.depth_intrinsics = color, depth
        cal.T_color_depth = np.asarray(getattr(calibration, "T_color_depth", np.eye(4)), dtype=np.float64)
        cal.__post_init__()
        return cal
    if path is not None:
        return load_calibration_file(path)
    return default_calibration()
