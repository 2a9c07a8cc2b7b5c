"""The dev tools are pinned: ruff exactly in the test extra, MAVProxy exactly in tools/test.sh (installed
with --no-deps: pyproject.toml says why it is not in the extra); the installed versions are the pinned ones."""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _pin(spec: str, name: str) -> str:
    m = re.fullmatch(rf"{name}==([0-9][0-9A-Za-z.]*)", spec.strip(), flags=re.IGNORECASE)
    assert m, f"{spec!r} is not an exact pin of {name}"
    return m.group(1)


def test_ruff_is_pinned_exactly_in_the_test_extra():
    test = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
    (spec,) = [d for d in test if d.lower().startswith("ruff")]
    pinned = _pin(spec, "ruff")
    try:
        installed = importlib.metadata.version("ruff")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("ruff is not installed (pip install -e '.[test]')")
    assert installed == pinned, f"installed ruff {installed}, pinned {pinned}: pip install -e '.[test]'"


def test_mavproxy_is_pinned_and_installed_without_its_gui_dependencies():
    script = (REPO / "tools" / "test.sh").read_text()
    (line,) = [ln for ln in script.splitlines() if "mavproxy" in ln.lower() and "pip install" in ln]
    assert "--no-deps" in line
    (spec,) = re.findall(r"'(mavproxy==[^']+)'", line, flags=re.IGNORECASE)
    pinned = _pin(spec, "mavproxy")
    test = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
    assert not [d for d in test if d.lower().startswith("mavproxy")]
    try:
        installed = importlib.metadata.version("MAVProxy")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("MAVProxy is not installed (bash tools/test.sh installs it)")
    assert installed == pinned
