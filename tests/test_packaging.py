"""One import namespace and enforced layers: what a maintainer and an installer can rely on."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LAYERS = ("acquisition", "analysis", "core", "drivers", "mocks", "nbv", "safety")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def test_every_layer_folder_is_linked_into_the_namespace():
    for name in LAYERS:
        link = REPO / "woundscan" / name
        assert link.is_symlink() and os.readlink(link) == f"../{name}", f"woundscan/{name} must link ../{name}"
        assert (REPO / name / "__init__.py").is_file()


def test_no_code_imports_a_layer_by_its_bare_folder_name():
    # Inside the repository `import drivers` would still resolve (the folder is on sys.path from the
    # working directory) and load a second copy of every module: only woundscan.<folder> is right.
    bare = re.compile(rf"^\s*(?:from|import)\s+({'|'.join(LAYERS)})(?:\.|\s|$)", re.M)
    offenders = []
    for folder in (*LAYERS, "tests", "bench", "scripts"):
        for path in (REPO / folder).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            offenders += [f"{path.relative_to(REPO)}: {m.group(0).strip()}" for m in bare.finditer(text)]
    assert not offenders, offenders


def _lint_imports(cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=240,
                          env=env)


def test_import_contracts_are_kept():
    r = _lint_imports(REPO)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("core/errors.py", "import woundscan.drivers.kinova.kinematics  # noqa\n", "layers"),
    ("acquisition/station/daemon.py", "import woundscan.mocks.arm_sim  # noqa\n", "simulated bench"),
    ("analysis/errors.py", "import woundscan.nbv.types  # noqa\n", "analysis imports woundscan.core only"),
    ("analysis/errors.py", "import woundscan.acquisition.recording.bundle  # noqa\n", "layers"),
])
def test_import_contracts_refuse_a_deliberate_violation(tmp_path, module, line, contract):
    # A copy of the tree (links resolved) with one forbidden import; the copy comes first on the path.
    copy = tmp_path / "tree"
    shutil.copytree(REPO / "woundscan", copy / "woundscan", symlinks=False,
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(REPO / "pyproject.toml", copy / "pyproject.toml")
    target = copy / "woundscan" / module
    target.write_text(line + target.read_text(encoding="utf-8"), encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(copy)}
    r = _lint_imports(copy, env)
    assert r.returncode != 0, r.stdout[-2000:]
    assert "BROKEN" in r.stdout.upper() and contract in r.stdout, r.stdout[-2000:]
    modname = "woundscan." + module.removesuffix(".py").replace("/", ".")
    assert modname in r.stdout, r.stdout[-2000:]


def test_the_wheel_installs_one_top_level_package(tmp_path):
    # Built from a copy: an in-tree build leaves build/ and *.egg-info in the working tree.
    src = tmp_path / "src"
    shutil.copytree(REPO, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "scans", "build", "*.egg-info", "__pycache__", "tests", "bench", "docs"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(tmp_path), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (wheel,) = tmp_path.glob("woundscan-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"woundscan", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, tops
    for name in LAYERS:
        assert f"woundscan/{name}/__init__.py" in names
    # data files the code loads at run time travel with it
    for data in ("woundscan/drivers/kinova/arm.proto", "woundscan/drivers/kinova/gen3.urdf", "woundscan/soup.json"):
        assert data in names
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "woundscan = woundscan.acquisition.cli:main" in entry
