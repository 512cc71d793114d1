"""The documentation's generated parts: the API pages cover every ``__all__``, the measurements page
shows the saved bench outputs with their commands. (The build itself, ``sphinx-build -W``, is the
docs step of .ci/run.)"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"servotune_docs_{name}", DOCS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def api_pages(tmp_path_factory):
    out = tmp_path_factory.mktemp("api")
    modules = _load("apigen").write_pages(out)
    return out, modules


@pytest.mark.parametrize("package", ["servotune.kernel", "servotune.sysid", "servotune.design", "servotune.runtime"])
def test_every_public_name_of_a_layer_has_an_entry(api_pages, package):
    out, _ = api_pages
    text = (out / f"{package}.rst").read_text(encoding="utf-8")
    entries = set(re.findall(r"^   (\w+)$", text.split(".. autosummary::", 1)[1], flags=re.M))
    assert entries == set(importlib.import_module(package).__all__)


def test_every_module_with_an_all_has_a_page_in_the_index(api_pages):
    out, modules = api_pages
    assert {"servotune.pipeline", "servotune.design.methods", "servotune.kernel.kinds"} <= set(modules)
    index = (out / "index.rst").read_text(encoding="utf-8")
    for module in modules:
        assert (out / f"{module}.rst").exists()
        assert f"   {module}\n" in index


def test_the_measurements_page_shows_each_saved_output_with_its_command(tmp_path, monkeypatch):
    measurements = _load("measurements")
    monkeypatch.setattr(measurements, "SAVED", tmp_path)
    record = {"schema": measurements.SCHEMA, "name": "float_paths", "title": "T", "command": "python bench/x.py",
              "returncode": 0, "stdout": "ratio 3.1x\n", "stderr_tail": "", "wall_s": 1.0,
              "load_average_before": 0.5, "load_average_after": 0.6, "cpus": 2, "date": "d", "commit": "abc"}
    (tmp_path / "float_paths.json").write_text(json.dumps(record), encoding="utf-8")
    text = measurements.page(measurements.load_saved())
    assert "python bench/x.py" in text and "ratio 3.1x" in text and "`abc`" in text
    assert "Not yet saved" in text  # the other benches of the table
    (tmp_path / "float_paths.json").write_text(json.dumps({**record, "schema": "other/1"}), encoding="utf-8")
    with pytest.raises(ValueError, match="not a servotune.measurement/1 record"):
        measurements.load_saved()


def test_the_saved_measurements_are_valid_records():
    measurements = _load("measurements")
    for record in measurements.load_saved():
        assert record["command"].startswith("python bench/")
        assert record["stdout"].strip(), record["name"]


def test_the_guide_includes_every_guide_page_by_a_glob():
    index = (DOCS / "guide" / "index.md").read_text(encoding="utf-8")
    assert ":glob:" in index and "\n*\n" in index
