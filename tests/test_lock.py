"""The installed environment is the locked one: every package of requirements.lock at its locked version,
nothing unlocked beside it, and pyproject.toml's requirements met by the lock. A drift is one line
(`rm -r .venv && make test` rebuilds .venv from the lock; `make lock` refreshes the lock after a change
to pyproject.toml)."""

import importlib.metadata
import re
import sysconfig
import tomllib

import pytest
from conftest import ROOT
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

LOCK = ROOT / "requirements.lock"
NOT_LOCKED = {"pip", "oprl"}
"""The installer (the venv's own) and the project itself (installed editable from the tree)."""


def locked(text: str) -> dict[str, str]:
    """Canonical name -> version of each `name==version` pin of a requirements-format lock."""
    pins = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)", text, flags=re.MULTILINE)
    return {canonicalize_name(name): version for name, version in pins}


def installed() -> dict[str, str]:
    """Canonical name -> version of every distribution installed in this environment's site-packages
    (not copies vendored elsewhere on sys.path: `import ray` adds ray/thirdparty_files with psutil)."""
    site = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    return {canonicalize_name(d.metadata["Name"]): d.version for d in importlib.metadata.distributions(path=site)}


def drift(pins: dict[str, str], present: dict[str, str]) -> list[str]:
    """One line per locked package missing or at another version, and per unlocked package present."""
    present = {name: version for name, version in present.items() if name not in NOT_LOCKED}
    lines = [
        f"{name}=={want} is locked but {'not installed' if name not in present else present[name] + ' is installed'}"
        for name, want in sorted(pins.items())
        if present.get(name) != want
    ]
    lines += [f"{name} {present[name]} is installed but not locked" for name in sorted(set(present) - set(pins))]
    return lines


def unmet(pyproject: dict, pins: dict[str, str]) -> list[str]:
    """pyproject.toml requirements (dependencies and every extra) that the lock does not satisfy."""
    project = pyproject["project"]
    wanted = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    lines = []
    for text in wanted:
        req = Requirement(text)
        have = pins.get(canonicalize_name(req.name))
        if have is None or not req.specifier.contains(have, prereleases=True):
            lines.append(f"pyproject.toml asks for {text} but the lock has {have or 'none'}")
    return lines


def fail_with(lines: list[str], fix: str) -> None:
    if lines:
        pytest.fail(f"{LOCK.name}: {'; '.join(lines)} ({fix})", pytrace=False)


def test_every_locked_package_is_installed_at_its_locked_version_and_nothing_else():
    fail_with(drift(locked(LOCK.read_text()), installed()), "`rm -r .venv && make test` rebuilds .venv from the lock")


def test_the_lock_satisfies_pyproject():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    fail_with(unmet(pyproject, locked(LOCK.read_text())), "run `make lock` after changing pyproject.toml")


def test_the_lock_pins_torch_as_the_cpu_wheel_with_hashes():
    text = LOCK.read_text()
    assert locked(text)["torch"].endswith("+cpu")
    assert not [name for name in locked(text) if name.startswith("nvidia-")]  # no CUDA runtime pulled in
    entries = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2])  # one entry per pin, after the header
    assert entries and all("--hash=sha256:" in entry for entry in entries if "==" in entry)


def test_drift_names_the_package_and_both_versions_in_one_line():
    """A planted case: one package at another version, one missing, one extra, one unlocked-but-allowed."""
    pins = locked("ray==2.61.0 \\\n    --hash=sha256:ab\nTyping_Extensions==4.15.0 \\\n    --hash=sha256:cd\n")
    present = {"ray": "2.60.1", "numpy": "2.4.6", "pip": "23.2.1", "oprl": "0.1.0"}
    assert drift(pins, present) == [
        "ray==2.61.0 is locked but 2.60.1 is installed",
        "typing-extensions==4.15.0 is locked but not installed",
        "numpy 2.4.6 is installed but not locked",
    ]
    assert drift(pins, {"ray": "2.61.0", "typing-extensions": "4.15.0", "pip": "25.0"}) == []
    pyproject = {"project": {"dependencies": ["ray>=2.62"], "optional-dependencies": {"x": ["typing_extensions"]}}}
    assert unmet(pyproject, pins) == ["pyproject.toml asks for ray>=2.62 but the lock has 2.61.0"]
