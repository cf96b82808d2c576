from pathlib import Path

import pytest

from woundscan.acquisition.settings import load_config
from woundscan.core.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_example_station_config_is_valid():
    cfg = load_config(REPO / "station.example.toml")
    assert cfg.mode == "sim" and cfg.sim.scene == "seymour-stage3"
    assert cfg.planner.max_views == 12
    assert cfg.safety.zones.min_standoff_m == pytest.approx(0.40)


def test_defaults_are_the_simulated_bench():
    cfg = load_config(None, {"sim.seed": 7, "station.out_dir": "/tmp/x"})
    assert cfg.sim is not None and cfg.sim.seed == 7 and str(cfg.station.out_dir) == "/tmp/x"


@pytest.mark.parametrize("text, needle", [
    ("[planner]\nmax_views = 0\n", "planner.max_views = 0"),
    ("[station]\nname = \"Patient Smith\"\n", "station.name"),
    ("[sim]\ntime_scale = 500\n", "sim.time_scale = 500"),
    ("[scan]\nscan_timeout = 3\n", "scan.scan_timeout: unknown setting"),
    ("mode = \"cloud\"\n", "mode"),
])
def test_invalid_config_names_the_field(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert needle in str(e.value) and str(p) in str(e.value)


def test_set_overrides_parse_json_values_and_reject_malformed_items():
    import argparse

    from woundscan.acquisition.commands.scan import config_overrides

    def ns(*items):
        return argparse.Namespace(sim=True, scene=None, seed=None, time_scale=None, out=None, set=list(items))

    o = config_overrides(ns("supervisor.loop_lag_limit_s=0.2", "station.name=ward3", "sim.estop_device=false"))
    assert o["supervisor.loop_lag_limit_s"] == 0.2 and o["station.name"] == "ward3" and o["sim.estop_device"] is False
    cfg = load_config(None, o)
    assert cfg.supervisor.loop_lag_limit_s == 0.2 and cfg.sim.estop_device is False
    with pytest.raises(ConfigError, match="expected SECTION.KEY=VALUE"):
        config_overrides(ns("supervisor.loop_lag_limit_s"))
    with pytest.raises(ConfigError, match="loop_lag_limit_s"):
        load_config(None, config_overrides(ns("supervisor.loop_lag_limit_s=99")))
