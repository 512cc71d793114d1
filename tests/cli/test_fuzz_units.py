"""Hostile units for every command that reads them: units rows, unit-bearing names, ``--u-range``,
``--y-units`` and rig objects in model files. Each ends as a model (exit 0, nothing touched that was
not asked for) or as one ``error:`` line with exit status 2, never a traceback, never a lost file."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from servotune.cli import main
from servotune.kernel.model_file import MODEL_SCHEMA
from servotune.kernel.rig import CE110

FAST = settings(max_examples=30, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
T = np.arange(80) * 0.01
U = np.where(T < 0.2, 0.5, 1.5)
Y = 0.47 + 0.9 * (1 - np.exp(-np.maximum(T - 0.2, 0) / 0.1)) + 0.003 * np.sin(7 * np.arange(80))


def _rows(scale_y: float = 1.0) -> str:
    return "\n".join(f"{float(a)!r},{float(b)!r},{float(c) * scale_y!r}" for a, b, c in zip(T, U, Y))


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _call(argv, capsys):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _contract(code, err, before, after, written=()):
    assert "Traceback" not in err, err
    assert code in (0, 2), (code, err)
    if code == 2:
        errors = [line for line in err.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and err.strip().splitlines()[-1].startswith("error:"), err
        assert after == before, "a refused command changed a file"
    else:
        assert "error:" not in err
        assert {k: v for k, v in after.items() if k not in written} == before


@pytest.fixture
def ws(tmp_path):
    (tmp_path / "model.json").write_text(json.dumps({"schema": MODEL_SCHEMA, "K": 0.946, "T": 0.4425, "L": 0.0325,
                                                     "rig": CE110.to_dict()}))
    return tmp_path


UNIT_CELLS = st.sampled_from(["s", "ms", "h", "min", "V", "mV", "%", "rpm", "RPM", "U/min", "rad/s", "°C", "degC",
                              "K", "°F", "deg", "furlong", "", "µs", "1/min", "Hz", "%%", "°", "V/V", "nan", "1e3",
                              "rad", "s;V", "\u00a0V", "ＲＰＭ"])
NAMES = st.sampled_from(["t", "Zeit [s]", "time_ms", "u", "Q1 (%)", "PWM", "y", "speed_rpm", "T1 [°C]",
                         "omega (rad/s)", "temp_K", "Geschwindigkeit_rpm", "x (furlong)", "[]", "()", "_rpm"])


@FAST
@given(units=st.lists(UNIT_CELLS, min_size=3, max_size=3), names=st.lists(NAMES, min_size=3, max_size=3),
       scale_y=st.sampled_from([1.0, 200.0, 3000.0, -1.0, 1e6]))
def test_drawn_units_rows_and_names_keep_the_contract(ws, capsys, units, names, scale_y):
    lines = [",".join(names), ",".join(units), _rows(scale_y)]
    (ws / "rec.csv").write_text("\n".join(lines) + "\n")
    before = _snapshot(ws)
    code, out, err = _call(["identify", ws / "rec.csv", "--json"], capsys)
    _contract(code, err, before, _snapshot(ws))
    if code == 0:
        report = json.loads(out)
        assert report["units"]["K"] == report["rig"]["K_unit"]


@pytest.mark.parametrize("argv, expect", [
    (["identify", "rec.csv", "--y-units", "furlong"], "not a sensor unit"),
    (["identify", "rec.csv", "--y-units", "ms"], "not a sensor unit"),
    (["identify", "rec.csv", "--u-range", "5", "5"], "--u-range"),
    (["identify", "rec.csv", "--u-range", "5", "-5"], "--u-range"),
    (["identify", "rec.csv", "--u-range", "0", "1e9"], "allowed range"),
    (["identify", "rec.csv", "--u-range", "nan", "1"], "allowed range"),
    (["identify", "rec.csv", "--u-range", "0"], "expected 2"),
    (["identify", "rec.csv", "--y-units", "rpm", "--rpm-per-volt", "200"], "--rpm-per-volt"),
    (["design", "model.json", "--u-range", "3", "-3"], "--u-range"),
    (["design", "model.json", "--u-range", "inf", "3"], "allowed range"),
    (["validate", "model.json", "ctrl.json", "rec.csv", "--u-range", "1", "1"], "--u-range"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else v)
def test_hostile_rig_options_are_one_error_line(ws, capsys, argv, expect):
    (ws / "rec.csv").write_text("t,u,y\n" + _rows() + "\n")
    (ws / "ctrl.json").write_text("{}")
    before = _snapshot(ws)
    os.chdir(ws)
    code, out, err = _call(argv, capsys)
    _contract(code, err, before, _snapshot(ws))
    assert code == 2 and expect.lower() in err.lower(), err


@pytest.mark.parametrize("units, y_units, expect", [
    ("s,V,degC", "rpm", "states the output in degC"),
    ("s,V,furlong", None, "accepted units"),
    ("s,V,K", None, "°C"),
    ("s,degC,V", None, "accepted units"),
    ("rpm,V,V", None, "accepted units"),
])
def test_contradicting_or_unknown_units_are_refused(ws, capsys, units, y_units, expect):
    (ws / "rec.csv").write_text("t,u,y\n" + units + "\n" + _rows() + "\n")
    before = _snapshot(ws)
    code, out, err = _call(["identify", ws / "rec.csv", "-o", ws / "m.json"]
                           + (["--y-units", y_units] if y_units else []), capsys)
    _contract(code, err, before, _snapshot(ws))
    assert code == 2 and expect in err, err


@pytest.mark.parametrize("rig", [
    "not an object", {"actuator": "x"}, {"actuator": {"min": 5, "max": 1}, "sensor": {"unit": "rpm",
                                                                                     "quantity": "speed",
                                                                                     "rpm_per_unit": 1}},
    {"actuator": {"min": 0, "max": 24}, "sensor": {"unit": "furlong"}},
    {"actuator": {"min": 0, "max": 24, "unit": "A"}, "sensor": {"unit": "V"}},
    {"actuator": {"min": 0, "max": 24}, "sensor": {"unit": "rpm", "quantity": "speed", "rpm_per_unit": -1}},
    {"actuator": {"min": "0", "max": 24}, "sensor": {"unit": "V"}},
    {"actuator": {"min": 0, "max": 24}, "sensor": {"unit": "degC", "quantity": "temperature"}, "step": 0},
])
@pytest.mark.parametrize("command", ["design", "simulate"])
def test_a_malformed_rig_in_a_model_file_is_one_error_line(ws, capsys, rig, command):
    assert main(["design", str(ws / "model.json"), "-o", str(ws / "ctrl.json")]) == 0  # a good CE110 controller
    (ws / "model.json").write_text(json.dumps({"schema": MODEL_SCHEMA, "K": 0.946, "T": 0.4425, "L": 0.0325,
                                               "rig": rig}))
    capsys.readouterr()
    before = _snapshot(ws)
    argv = ["design", ws / "model.json", "-o", ws / "c.json"] if command == "design" else \
        ["simulate", ws / "model.json", ws / "ctrl.json"]
    code, out, err = _call(argv, capsys)
    _contract(code, err, before, _snapshot(ws))
    assert code == 2 and "'rig'" in err, err


def test_an_old_schema_file_with_a_rig_is_refused(ws, capsys):
    (ws / "model.json").write_text(json.dumps({"schema": "servotune.model/1", "K": 0.946, "T": 0.4425, "L": 0.0325,
                                               "rig": CE110.to_dict()}))
    code, out, err = _call(["design", ws / "model.json"], capsys)
    assert code == 2 and "has no 'rig'" in err


def test_an_old_schema_file_loads_as_a_ce110(ws, capsys):
    (ws / "model.json").write_text(json.dumps({"schema": "servotune.model/1", "K": 0.946, "T": 0.4425, "L": 0.0325}))
    code, out, err = _call(["design", ws / "model.json", "--json"], capsys)
    assert code == 0 and "rig" not in json.loads(out)  # a CE110 controller file, as before
