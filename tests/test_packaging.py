"""Packaging: the version, ``servotune --version``, the extras, the pinned static tools."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import servotune

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
EXTRAS = PROJECT["optional-dependencies"]


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower()


def test_the_version_is_one_number_everywhere():
    assert PROJECT["version"] == servotune.__version__ == "0.2.0"
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert f"## {servotune.__version__}" in changelog


def test_servotune_version_prints_it_and_exits_0():
    proc = subprocess.run([sys.executable, "-m", "servotune", "--version"], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"servotune {servotune.__version__}"
    assert proc.stderr == ""


def test_the_daq_extra_pulls_nidaqmx():
    assert "nidaqmx" in {_name(r) for r in EXTRAS["daq"]}


def test_the_static_tools_are_pinned_exactly():
    pins = {_name(r): r for r in EXTRAS["test"]}
    for tool in ("ruff", "mypy"):
        assert re.fullmatch(rf"{tool}==\d+(\.\d+)+", pins[tool]), pins[tool]


def test_the_test_extra_holds_what_the_docs_build_needs():
    # .ci/run builds the site in the venv made by the README's test command ('.[test]').
    assert {_name(r) for r in EXTRAS["docs"]} <= {_name(r) for r in EXTRAS["test"]}
