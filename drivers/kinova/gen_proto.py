"""Reproducible code generation for ``arm.proto`` (``python -m woundscan.drivers.kinova.gen_proto``)
and the simulator's ``mocks/sim_truth.proto``.

The generated modules are committed in ``drivers/kinova/pb/`` and ``mocks/pb/`` so that installing
woundscan never needs protoc. They are only reproducible byte for byte with the same protoc, so the default target
refuses any grpcio-tools other than ``PINNED_GRPCIO_TOOLS`` (a test regenerates into a temporary
directory and compares).

``--legacy`` is for the Kortex bridge's own environment (kortex_api needs protobuf 3.20, whose
runtime cannot load code from a current protoc): it generates into ``drivers/kinova/pb_legacy/``
with whatever grpcio-tools that environment has, and that directory is never committed.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from importlib import metadata
from pathlib import Path

PINNED_GRPCIO_TOOLS = "1.86.0"
PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parent.parent
PROTO_REL = Path("drivers/kinova/arm.proto")
GENERATED = ("arm_pb2.py", "arm_pb2_grpc.py", "arm_pb2.pyi")
SIM_PROTO_REL = Path("mocks/sim_truth.proto")
SIM_GENERATED = ("sim_truth_pb2.py", "sim_truth_pb2_grpc.py", "sim_truth_pb2.pyi")
SIM_PACKAGE = "woundscan.mocks.pb"
SIM_PB_DIR = REPO_ROOT / "mocks" / "pb"


def _protoc(args: list[str]) -> None:
    from grpc_tools import protoc

    rc = protoc.main(["grpc_tools.protoc", *args])
    if rc != 0:
        raise SystemExit(f"gen_proto: protoc failed with exit code {rc}")


def generate(out_dir: Path, package: str, with_pyi: bool = True, *, proto: Path = PROTO_REL,
             names: tuple[str, ...] = GENERATED, arm_package: str | None = None) -> list[Path]:
    """Generate ``proto``'s modules into ``out_dir`` with imports rewritten to ``package`` (and the
    arm messages it imports to ``arm_package``); return the files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    arm_package = arm_package or package
    with tempfile.TemporaryDirectory() as tmp:
        # protoc names the descriptor after the path relative to -I; keep it unique in the global pool
        args = [f"-I{REPO_ROOT}", f"--python_out={tmp}", f"--grpc_python_out={tmp}"]
        if with_pyi:
            args.append(f"--pyi_out={tmp}")
        _protoc([*args, str(REPO_ROOT / proto)])
        src = Path(tmp) / proto.parent
        own = ".".join(proto.parent.parts)
        written = []
        for name in names:
            f = src / name
            if not f.exists():
                continue
            text = f.read_text(encoding="utf-8")
            # generated code imports messages by the proto's path; point it at the real packages
            text = re.sub(r"^from drivers\.kinova import arm_pb2 as", f"from {arm_package} import arm_pb2 as", text,
                          flags=re.M)
            text = re.sub(rf"^from {re.escape(own)} import (\w+_pb2) as", rf"from {package} import \1 as", text,
                          flags=re.M)
            target = out_dir / name
            target.write_text(text, encoding="utf-8")
            written.append(target)
    return written


def generate_sim_truth(out_dir: Path = SIM_PB_DIR) -> list[Path]:
    return generate(out_dir, SIM_PACKAGE, proto=SIM_PROTO_REL, names=SIM_GENERATED,
                    arm_package="woundscan.drivers.kinova.pb")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m woundscan.drivers.kinova.gen_proto", description=__doc__.split("\n\n")[0])
    ap.add_argument("--legacy", action="store_true",
                    help="generate drivers/kinova/pb_legacy for an old protobuf runtime (Kortex bridge env)")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: the package's own)")
    args = ap.parse_args(argv)
    try:
        tools_version = metadata.version("grpcio-tools")
    except metadata.PackageNotFoundError:
        print("gen_proto: grpcio-tools is not installed (pip install grpcio-tools)", file=sys.stderr)
        return 1
    if args.legacy:
        out = args.out or PACKAGE_DIR / "pb_legacy"
        files = generate(out, "woundscan.drivers.kinova.pb_legacy", with_pyi=False)
        (out / "__init__.py").write_text('"""arm.proto for an old protobuf runtime (generated, not committed)."""\n')
        (out / ".gitignore").write_text("*\n")
    else:
        if tools_version != PINNED_GRPCIO_TOOLS and args.out is None:
            print(f"gen_proto: grpcio-tools {tools_version} is installed but the committed code is generated "
                  f"with {PINNED_GRPCIO_TOOLS}; install that version (pip install grpcio-tools=="
                  f"{PINNED_GRPCIO_TOOLS}) or pass --out to write elsewhere", file=sys.stderr)
            return 1
        out = args.out or PACKAGE_DIR / "pb"
        files = generate(out, "woundscan.drivers.kinova.pb")
        files += generate_sim_truth(args.out / "sim" if args.out else SIM_PB_DIR)
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
