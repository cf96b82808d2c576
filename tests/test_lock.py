"""requirements.lock is what pyproject.toml asks for, what is installed, and what the SOUP list names."""

from __future__ import annotations

import json
import shutil
from importlib import metadata

import pytest
from packaging.requirements import Requirement

from scripts import soup

pytestmark = pytest.mark.unit


def _norm(name: str) -> str:
    return soup._norm(name)


@pytest.fixture(scope="module")
def lock() -> dict[str, dict]:
    return {_norm(k): v for k, v in soup.read_lock().items()}


def _stamped_digest() -> str:
    for line in soup.LOCK.read_text(encoding="utf-8").splitlines():
        if line.startswith("# pyproject-dependencies-sha256:"):
            return line.split(":", 1)[1].strip()
    raise AssertionError("requirements.lock has no pyproject-dependencies-sha256 line (run make lock)")


def test_lock_was_resolved_for_the_current_pyproject_ranges():
    assert _stamped_digest() == soup.pyproject_digest(), (
        "pyproject.toml's dependency ranges changed since requirements.lock was resolved: run `make lock`")


def test_a_changed_range_changes_the_digest(tmp_path, monkeypatch):
    changed = tmp_path / "pyproject.toml"
    shutil.copy(soup.PYPROJECT, changed)
    text = changed.read_text(encoding="utf-8")
    assert '"numpy>=1.26,<3"' in text
    changed.write_text(text.replace('"numpy>=1.26,<3"', '"numpy>=1.26,<2.5"'), encoding="utf-8")
    before = soup.pyproject_digest()
    monkeypatch.setattr(soup, "PYPROJECT", changed)
    assert soup.pyproject_digest() != before


def test_every_requirement_is_locked_within_its_range(lock):
    import tomllib

    project = tomllib.loads(soup.PYPROJECT.read_text(encoding="utf-8"))["project"]
    for spec in project["dependencies"] + project["optional-dependencies"]["dev"]:
        req = Requirement(spec)
        entry = lock.get(_norm(req.name))
        assert entry is not None, f"{req.name} is required by pyproject.toml but not in requirements.lock"
        assert req.specifier.contains(entry["version"], prereleases=True), (
            f"requirements.lock has {req.name}=={entry['version']}, outside pyproject.toml's {req.specifier}")


def test_every_locked_pin_has_hashes():
    text = soup.LOCK.read_text(encoding="utf-8")
    blocks = [b for b in text.split("\n") if soup._PIN.match(b)]
    assert blocks and all(b.rstrip().endswith("\\") for b in blocks), "a pin without --hash lines"
    assert text.count("--hash=sha256:") >= len(blocks)


def test_what_is_installed_is_what_is_locked(lock):
    installed = {_norm(d.metadata["Name"]): d.version for d in metadata.distributions()}
    wrong = {name: (entry["version"], installed.get(name)) for name, entry in lock.items()
             if installed.get(name) != entry["version"]}
    assert not wrong, f"installed versions differ from requirements.lock (locked, installed): {wrong}"
    extra = sorted(set(installed) - set(lock) - {"woundscan"})
    assert not extra, f"installed but not locked: {extra}"


def test_soup_list_names_every_locked_distribution(lock):
    doc = json.loads(soup.SOUP_JSON.read_text(encoding="utf-8"))
    entries = {_norm(e["name"]): e for e in doc["distributions"]}
    assert {k: v["version"] for k, v in lock.items()} == {k: e["version"] for k, e in entries.items()}, (
        "woundscan/soup.json is stale: run `.venv/bin/python -m scripts.soup`")
    for e in entries.values():
        assert e["licence"] and e["purpose"], e
    assert entries["ruckig"]["purpose"].startswith("jerk-limited")
    assert entries["pydantic-core"]["purpose"] == "required by pydantic"


def test_bundle_software_section_ships_the_soup_list():
    from woundscan.acquisition.recording.bundle import software_versions

    sw = software_versions()
    names = {_norm(e["name"]): e for e in sw["soup"]}
    assert names["open3d"]["version"] == sw["open3d"] == metadata.version("open3d")
    assert {"name", "version", "licence", "purpose"} <= set(names["open3d"])
