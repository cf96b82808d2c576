"""arm.proto: the committed generated code is exactly what the pinned codegen produces, and the
trajectory codec round-trips."""

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from woundscan.drivers.kinova import gen_proto
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.contract import trajectory_from_msg, trajectory_to_msg
from woundscan.core.trajectory import JointTrajectory

PB_DIR = Path(gen_proto.__file__).parent / "pb"


def test_committed_code_matches_a_fresh_generation(tmp_path):
    if metadata.version("grpcio-tools") != gen_proto.PINNED_GRPCIO_TOOLS:
        pytest.fail(f"grpcio-tools {metadata.version('grpcio-tools')} installed, code is pinned to "
                    f"{gen_proto.PINNED_GRPCIO_TOOLS}")
    written = gen_proto.generate(tmp_path, "woundscan.drivers.kinova.pb")
    assert sorted(p.name for p in written) == sorted(gen_proto.GENERATED)
    for p in written:
        assert p.read_bytes() == (PB_DIR / p.name).read_bytes(), f"{p.name} is stale: run make proto"
    # a second run is byte-identical too (no timestamps, no absolute paths)
    again = gen_proto.generate(tmp_path / "again", "woundscan.drivers.kinova.pb")
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in written]
    assert b"/work/" not in (PB_DIR / "arm_pb2.py").read_bytes()
    # the simulator's SimTruth has its own proto (mocks/sim_truth.proto); arm.proto knows nothing of it
    sim = gen_proto.generate_sim_truth(tmp_path / "sim")
    assert sorted(p.name for p in sim) == sorted(gen_proto.SIM_GENERATED)
    for p in sim:
        assert p.read_bytes() == (gen_proto.SIM_PB_DIR / p.name).read_bytes(), f"{p.name} is stale: run make proto"
    assert b"SimTruth" not in (PB_DIR / "arm_pb2.py").read_bytes()
    assert not hasattr(pb, "INJECTED_FAULT_BLOCK_JOINT")


def test_gen_proto_refuses_unpinned_tools(monkeypatch, capsys):
    monkeypatch.setattr(gen_proto, "PINNED_GRPCIO_TOOLS", "0.0.1")
    assert gen_proto.main([]) == 1
    assert "0.0.1" in capsys.readouterr().err


def test_trajectory_codec_round_trip_and_errors():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 11)
    tr = JointTrajectory(t, rng.normal(size=(11, 7)), rng.normal(size=(11, 7)), rng.normal(size=(11, 7)))
    back = trajectory_from_msg(pb.JointTrajectory.FromString(trajectory_to_msg(tr).SerializeToString()))
    assert back.fingerprint() == tr.fingerprint()
    bad = trajectory_to_msg(tr)
    del bad.q_rad[-1]
    with pytest.raises(ValueError, match="q_rad has 76 values, expected 11x7"):
        trajectory_from_msg(bad)
    bad = trajectory_to_msg(tr)
    bad.t_s[3] = bad.t_s[2]
    with pytest.raises(ValueError, match="increase strictly"):
        trajectory_from_msg(bad)


def test_protocol_version_lives_in_the_contract():
    assert pb.PROTOCOL_VERSION_CURRENT == 1
    assert pb.ReasonCode.Name(8) == "REASON_WATCHDOG"
