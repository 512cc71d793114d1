"""The one units parser (servotune.kernel.units) and how every loader reads units through it: a
unit in a column name, a units row and an option give the same answer in identify and validate."""

import math

import numpy as np
import pytest

from servotune.kernel.errors import InputError
from servotune.kernel.rig import CE110, Rig, nice_step, rig_from_dict, sensor_unit
from servotune.kernel.units import parse_unit, time_scale_to_s, unit_in_name
from servotune.sysid.columns import resolve_columns
from servotune.sysid.csvload import parse_step_csv
from servotune.validation import read_closed_loop_record

RAD = 60.0 / (2.0 * math.pi)


@pytest.mark.parametrize("text, symbol, factor", [
    ("rpm", "rpm", 1.0), ("RPM", "rpm", 1.0), ("U/min", "rpm", 1.0), ("1/min", "rpm", 1.0), ("min^-1", "rpm", 1.0),
    ("rad/s", "rad/s", RAD), ("rad / s", "rad/s", RAD), ("°C", "degC", 1.0), ("degC", "degC", 1.0),
    ("deg C", "degC", 1.0), ("Celsius", "degC", 1.0), ("%", "%", 1.0), ("percent", "%", 1.0), ("V", "V", 1.0),
    ("mV", "mV", 1e-3), ("s", "s", 1.0), ("ms", "ms", 1e-3), ("µs", "us", 1e-6), ("min", "min", 60.0),
    ("h", "h", 3600.0)], ids=lambda v: str(v))
def test_spellings_parse_to_one_unit(text, symbol, factor):
    unit = parse_unit(text)
    assert unit.symbol == symbol and unit.factor == pytest.approx(factor, rel=1e-12)


@pytest.mark.parametrize("text", ["", "furlong", "deg", "Hz", "xyz"])
def test_unknown_or_ambiguous_units_are_none(text):
    assert parse_unit(text) is None


@pytest.mark.parametrize("text", ["K", "kelvin", "°F", "degF"])
def test_temperatures_with_an_offset_are_refused_with_the_reason(text):
    with pytest.raises(ValueError, match="°C"):
        parse_unit(text)


@pytest.mark.parametrize("name, symbol", [
    ("Geschwindigkeit_rpm", "rpm"), ("Speed (RPM)", "rpm"), ("speed_rpm", "rpm"), ("T1 [°C]", "degC"),
    ("temp_degC", "degC"), ("Q1 (%)", "%"), ("t_ms", "ms"), ("Zeit [s]", "s"), ("omega (rad/s)", "rad/s"),
    ("speed_rad_s", "rad/s"), ("u_V", "V")])
def test_units_in_column_names(name, symbol):
    assert unit_in_name(name).symbol == symbol


@pytest.mark.parametrize("name", ["y", "T1", "Time (since start)", "s", "rpm", "T2 [K]"])
def test_names_without_a_unit_we_read(name):
    assert unit_in_name(name) is None


def test_time_scale_to_s():
    assert [time_scale_to_s(u) for u in ("s", "ms", "min", "h")] == [1.0, 1e-3, 60.0, 3600.0]
    with pytest.raises(ValueError, match="not a time unit"):
        time_scale_to_s("rpm")


def _csv(header, units, t, u, y):
    rows = "\n".join(f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y))
    return f"{header}\n" + (f"{units}\n" if units else "") + rows + "\n"


T = np.arange(60) * 0.01
U = np.where(T < 0.15, 0.5, 1.5)
Y_V = 0.47 + 0.9 * (1 - np.exp(-np.maximum(T - 0.15, 0) / 0.08))


def test_a_suffix_unit_in_the_header_is_read_like_a_units_row():
    # identify used to miss "rpm" in Geschwindigkeit_rpm while validate found it (issue 22)
    by_name = parse_step_csv(_csv("Zeit,Spannung,Geschwindigkeit_rpm", None, T, U, Y_V * 200.0))
    by_row = parse_step_csv(_csv("Zeit,Spannung,Geschwindigkeit", "s,V,rpm", T, U, Y_V * 200.0))
    np.testing.assert_allclose(by_name.y_v, Y_V, rtol=1e-12)
    np.testing.assert_allclose(by_row.y_v, Y_V, rtol=1e-12)


def test_validate_reads_the_same_header_in_the_same_unit(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("t,r,u,Geschwindigkeit_rpm\n" + "\n".join(f"{float(a)!r},1.0,{float(b)!r},{float(c)!r}"
                                                              for a, b, c in zip(T, U, Y_V * 200.0)) + "\n")
    rec = read_closed_loop_record(path)
    np.testing.assert_allclose(rec.y_v, Y_V, rtol=1e-12)  # 200 RPM/V, as identify reads it
    kept = read_closed_loop_record(path, y_unit="rpm")
    np.testing.assert_allclose(kept.y_v, Y_V * 200.0, rtol=1e-12)
    in_rad = read_closed_loop_record(path, y_unit="rad/s")
    np.testing.assert_allclose(in_rad.y_v, Y_V * 200.0 / RAD, rtol=1e-12)


@pytest.mark.parametrize("units, y_unit, u_unit", [("s,%,degC", "degC", "%"), ("s,V,°C", "degC", "V"),
                                                   ("s,%,%", "%", "%"), ("h,V,V", "V", "V")])
def test_thermal_and_percent_units_rows_are_accepted_and_kept(units, y_unit, u_unit):
    rec = parse_step_csv(_csv("t,u,y", units, T, U, Y_V * 30.0))
    assert (rec.y_unit, rec.u_unit) == (y_unit, u_unit)
    if y_unit != "V":
        np.testing.assert_allclose(rec.y_v, Y_V * 30.0, rtol=1e-12)  # no tacho conversion of °C or %


def test_rpm_beyond_what_a_ce110_tacho_reads_stays_in_rpm_with_a_note():
    rec = parse_step_csv(_csv("t,u,speed_rpm", None, T, U, Y_V * 3000.0))
    assert rec.y_unit == "rpm" and rec.rpm_per_volt is None
    np.testing.assert_allclose(rec.y_v, Y_V * 3000.0, rtol=1e-12)
    assert any("not a CE110" in n for n in rec.notes)


def test_keep_units_keeps_rad_per_second():
    rec = parse_step_csv(_csv("t,u,omega (rad/s)", None, T, U, Y_V), keep_units=True)
    assert rec.y_unit == "rad/s"
    np.testing.assert_allclose(rec.y_v, Y_V, rtol=1e-12)


def test_rpm_per_volt_on_a_temperature_is_refused():
    with pytest.raises(InputError, match="converts a speed"):
        parse_step_csv(_csv("t,u,y", "s,%,degC", T, U, Y_V), rpm_per_volt=200.0)


def test_tclab_names_are_recognised():
    chosen, notes = resolve_columns("x", ["Time (s)", "T1 (°C)", "T2 (°C)", "Q1 (%)", "Q2 (%)"], 5,
                                    {"time": None, "input": None, "output": None})
    assert chosen == {"time": 0, "input": 3, "output": 1} and notes == []


@pytest.mark.parametrize("header", ["t,PWM,speed", "t,duty,speed", "time,heater,temp", "t,Q1,T1"])
def test_lab_names_for_duty_heater_and_temperature(header):
    chosen, notes = resolve_columns("x", header.split(","), 3, {"time": None, "input": None, "output": None})
    assert chosen == {"time": 0, "input": 1, "output": 2} and notes == []


# --- the rig description ------------------------------------------------------------------------

def test_ce110_is_the_default_and_round_trips():
    assert rig_from_dict(None) == CE110 and rig_from_dict(CE110.to_dict()) == CE110
    assert CE110.k_unit == "V/V" and CE110.design_scale() == 1.0 and CE110.output_in_converter_volts


def test_overrides_make_another_rig():
    rig = CE110.with_overrides(u_range=(0.0, 24.0), y_unit="RPM")
    assert (rig.u_min, rig.u_max, rig.y_unit, rig.k_unit, rig.rpm_per_y) == (0.0, 24.0, "rpm", "rpm/V", 1.0)
    assert rig_from_dict(rig.to_dict()) == rig and not rig.is_ce110


@pytest.mark.parametrize("bad", [dict(u_min=1.0, u_max=1.0), dict(u_min=0.0, u_max=5000.0), dict(u_unit="A"),
                                 dict(y_unit="K"), dict(step_y=0.0), dict(y_unit="degC", y_quantity="speed"),
                                 dict(u_min=float("nan"))])
def test_invalid_rigs_are_refused(bad):
    with pytest.raises(ValueError):
        Rig(**{**dict(name="x", y_unit="rpm", y_quantity="speed", rpm_per_y=1.0, y_min=None, y_max=None), **bad})


def test_sensor_unit_and_nice_step():
    assert [sensor_unit(t) for t in ("RPM", "°C", "%", "rad/s", "V")] == ["rpm", "degC", "%", "rad/s", "V"]
    with pytest.raises(ValueError):
        sensor_unit("ms")
    assert [nice_step(v) for v in (360.0, 6.0, 1.0, 0.03, 19.9)] == [200.0, 5.0, 1.0, 0.02, 10.0]


def test_a_positional_guess_that_fits_far_worse_than_the_swap_says_so(tmp_path, capsys):
    from servotune.cli import main
    from tests.cli.rig_plants import Plant, step_record

    # TCLab-like: the heater's temperature logged before the heater power, under unknown names
    t, u, y = step_record(Plant(0.6, 0.8, 0.1, offset=23.0), 0.02, (20.0, 40.0), 6.0, noise=0.005, seed=1)
    (tmp_path / "rec.csv").write_text("a,b,c\n" + "\n".join(
        f"{float(a)!r},{float(c)!r},{float(b)!r}" for a, b, c in zip(t, u, y)) + "\n")
    main(["identify", str(tmp_path / "rec.csv")])
    err = capsys.readouterr().err
    assert "taken by position" in err and "probably swapped" in err
    (tmp_path / "named.csv").write_text("a,b,c\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y)) + "\n")
    main(["identify", str(tmp_path / "named.csv")])
    err = capsys.readouterr().err
    assert "taken by position" in err and "swapped" not in err
