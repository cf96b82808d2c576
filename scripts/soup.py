"""The SOUP list (IEC 62304 §8: software of unknown provenance) from requirements.lock.

``python -m scripts.soup`` writes ``woundscan/soup.json``: one entry per locked distribution with
its version, licence (read from the installed distribution's metadata) and purpose (below for what
woundscan asks for by name; "required by …" from the lock's ``# via`` lines for the rest). The
bundle's ``software`` section ships it. ``--pyproject-digest`` prints the digest of the dependency
ranges that scripts/lock.sh stamps into the lock, so tests can tell a lock that is out of date.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements.lock"
PYPROJECT = ROOT / "pyproject.toml"
BUILD_REQUIREMENTS = ROOT / "scripts" / "build-requirements.in"
SOUP_JSON = ROOT / "woundscan" / "soup.json"

PURPOSE = {
    "numpy": "arrays: point clouds, transforms, images",
    "scipy": "rotations, KD-trees, Delaunay, least squares",
    "open3d": "point-cloud registration (ICP, FPFH/RANSAC), normals, ray casting, meshes",
    "pin": "Gen3 kinematics (Pinocchio): forward kinematics, Jacobians, IK",
    "coal": "collision checking of the arm against bed, patient and scanned surface",
    "ruckig": "jerk-limited trajectory generation",
    "eclipse-zenoh": "live telemetry and operator commands (pub/sub, queryables, mTLS)",
    "mcap": "reading MCAP recordings (recovery, tests)",
    "mcap-protobuf-support": "protobuf schemas in MCAP recordings",
    "foxglove-sdk": "MCAP writing and the live Foxglove WebSocket view",
    "foxglove-schemas-protobuf": "Foxglove message schemas (images, point clouds, transforms, logs)",
    "grpcio": "the arm service (gRPC) between the daemon and the arm server",
    "protobuf": "arm.proto and telemetry message serialisation",
    "opencv-python-headless": "colour image processing, wound detection, hand-eye solve, PNG files",
    "pyserial": "the e-stop and enabling device's serial line",
    "pydantic": "configuration validation",
    "onnxruntime": "the ONNX wound-detection backend",
    "scikit-learn": "clustering of frontier points and wound pixels",
    "psutil": "disk space, process supervision",
    "plyfile": "PLY scene files and bundle clouds with custom per-vertex properties",
    "PyGObject": "GStreamer bindings for the vision module's RTSP streams",
    "pyrealsense2": "USB RealSense camera backend",
    "cryptography": "the site PKI: CA and role certificates for the bus",
    "grpcio-tools": "development: regenerating arm.proto's Python code",
    "onnx": "tests: building a small ONNX detector model",
    "pytest": "tests: runner",
    "pytest-asyncio": "tests: asyncio support",
    "pytest-timeout": "tests: per-test time limits",
    "hypothesis": "tests: property-based tests of the safety gate",
    "trimesh": "tests: reading bundles as a user would, without woundscan",
    "websockets": "tests: a Foxglove WebSocket protocol client",
    "ruff": "development: lint",
    "import-linter": "development: layer contracts between the packages",
    "mypy": "development: type checking",
    "uv": "development: resolving requirements.lock",
    "setuptools": "build: packaging woundscan",
    "wheel": "build: packaging woundscan",
    "pip": "build: the installer the bootstrap runs",
}

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)")
_VIA = re.compile(r"^\s+#\s+(?:via\s+)?(\S.*)$")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def pyproject_digest() -> str:
    """sha256 of the dependency ranges the lock was resolved for (order-insensitive)."""
    project = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]
    build = [ln.strip() for ln in BUILD_REQUIREMENTS.read_text(encoding="utf-8").splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    specs = {"dependencies": sorted(project.get("dependencies", [])),
             "dev": sorted(project.get("optional-dependencies", {}).get("dev", [])),
             "build": sorted(build), "requires-python": project.get("requires-python", "")}
    return hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()


def read_lock(path: Path = LOCK) -> dict[str, dict]:
    """name → {"version", "via": [...]} from a uv/pip-tools style lock."""
    out: dict[str, dict] = {}
    current: dict | None = None
    in_via = False
    for line in path.read_text(encoding="utf-8").splitlines():
        m = _PIN.match(line)
        if m:
            current = out[m.group(1)] = {"version": m.group(2), "via": []}
            in_via = False
            continue
        if current is None:
            continue
        stripped = line.strip()
        if stripped.startswith("# via"):
            in_via = True
            rest = stripped[len("# via"):].strip()
            if rest:
                current["via"].append(rest)
        elif in_via and stripped.startswith("#"):
            current["via"].append(stripped.lstrip("#").strip())
        elif not stripped.startswith("--hash"):
            in_via = False
    return out


def licence_of(name: str) -> str:
    try:
        meta = metadata.metadata(name)
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"
    expr = meta.get("License-Expression")
    if expr:
        return expr.strip()
    classifiers = [c.split("::")[-1].strip() for c in meta.get_all("Classifier") or []
                   if c.startswith("License ::") and "OSI Approved" != c.split("::")[-1].strip()]
    if classifiers:
        return "; ".join(dict.fromkeys(classifiers))
    text = (meta.get("License") or "").strip()
    if text and len(text) <= 80 and "\n" not in text:
        return text
    return "see distribution metadata" if text else "unknown"


def purpose_of(name: str, via: list[str]) -> str:
    for key, value in PURPOSE.items():
        if _norm(key) == _norm(name):
            return value
    parents = [v for v in via if not v.startswith("-r ") and not v.endswith(".in") and v != "woundscan"
               and not v.startswith("woundscan ") and "pyproject.toml" not in v]
    return f"required by {', '.join(parents)}" if parents else "requested directly"


def soup(lock: Path = LOCK) -> list[dict]:
    return [{"name": name, "version": entry["version"], "licence": licence_of(name),
             "purpose": purpose_of(name, entry["via"])}
            for name, entry in sorted(read_lock(lock).items(), key=lambda kv: _norm(kv[0]))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scripts.soup", description=__doc__.splitlines()[0])
    ap.add_argument("--pyproject-digest", action="store_true", help="print the lock's pyproject digest")
    ap.add_argument("--out", type=Path, default=SOUP_JSON)
    args = ap.parse_args(argv)
    if args.pyproject_digest:
        print(pyproject_digest())
        return 0
    entries = soup()
    args.out.write_text(json.dumps({"format": "woundscan-soup", "version": 1, "lock": LOCK.name,
                                    "distributions": entries}, indent=1) + "\n", encoding="utf-8")
    print(f"soup: wrote {args.out.relative_to(ROOT)} ({len(entries)} distributions)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
