"""The backend registry (woundscan.core.registry): one table, extendable, with errors that name the backend."""

from __future__ import annotations

import sys
import types

import pytest

from woundscan.core import registry
from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova import server_main
from woundscan.drivers.phoxi.config import PhoxiControlConfig, PhoxiGigeConfig, make_scanner
from woundscan.drivers.realsense import RtspCameraConfig, make_camera


@pytest.fixture
def clean_entry_points(monkeypatch):
    registry._entry_points.cache_clear()
    yield
    registry._entry_points.cache_clear()


def test_every_built_in_backend_imports_and_is_callable():
    for kind, names in registry.BACKENDS.items():
        for name in names:
            assert callable(registry.load(kind, name)), (kind, name)


def test_each_kind_builds_its_backend_from_the_config_name():
    from woundscan.drivers.phoxi.gige import PhoxiGige
    from woundscan.drivers.phoxi.phoxi_control import PhoxiControlScanner
    from woundscan.drivers.realsense.rtsp import RtspVisionCamera

    assert type(make_scanner(PhoxiGigeConfig(serial="PHX-1"))) is PhoxiGige
    assert type(make_scanner(PhoxiControlConfig(device_id="PHX-2"))) is PhoxiControlScanner
    assert type(make_camera(RtspCameraConfig())) is RtspVisionCamera


def test_an_unknown_name_is_refused_naming_the_choices():
    with pytest.raises(registry.BackendNotFound) as e:
        registry.load("scanner", "laser-tag")
    assert isinstance(e.value, ConfigError)
    assert str(e.value) == "scanner backend 'laser-tag': unknown; choose one of gige, phoxi-control"
    with pytest.raises(ConfigError, match="no backend kind 'toaster'"):
        registry.load("toaster", "x")


def test_a_backend_whose_library_is_missing_names_the_module(monkeypatch):
    monkeypatch.setitem(registry.BACKENDS, "scanner", {**registry.BACKENDS["scanner"],
                                                      "vendor": "woundscan_no_such_vendor_sdk:Scanner"})
    with pytest.raises(registry.BackendNotFound, match=r"scanner backend 'vendor': cannot be imported: "
                                                       r"woundscan_no_such_vendor_sdk is missing"):
        registry.load("scanner", "vendor")


def test_a_site_adds_a_backend_by_entry_point(monkeypatch, clean_entry_points):
    mod = types.ModuleType("acme_site_arm")
    mod.create_backend = lambda section, source, time_scale, seed: ("acme", section, time_scale, seed)
    monkeypatch.setitem(sys.modules, "acme_site_arm", mod)

    class EP:
        name, value = "arm.acme", "acme_site_arm:create_backend"

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()] if group == "woundscan.backends"
                        else [])
    assert registry.available("arm") == ["acme", "kortex", "sim"]
    file, source = server_main.load_file(None)
    assert server_main.make_backend("acme", file, source, 2.0, 7) == ("acme", {}, 2.0, 7)


def test_the_arm_server_refuses_an_unknown_backend_in_one_line():
    file, source = server_main.load_file(None)
    with pytest.raises(registry.BackendNotFound, match="arm backend 'ur5': unknown; choose one of kortex, sim"):
        server_main.make_backend("ur5", file, source, 1.0, None)
