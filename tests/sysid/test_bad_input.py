"""Hostile or odd input to the sysid edge: units rows, encodings, bounded reads, strict model
files, and the warnings that say when a fitted model should not be trusted."""

import json
import math

import numpy as np
import pytest

from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import MAX_JSON_DEPTH, read_json
from servotune.kernel.model import DELAY_DOMINANT_RATIO, GAIN_RANGE, FopdtModel, check_plausible
from servotune.kernel.model_file import MODEL_SCHEMA, load_model_file
from servotune.sysid import csvload, diagnostics
from servotune.sysid.csvload import decode_csv_bytes, parse_step_csv, read_step_csv
from servotune.sysid.identify import identify
from tests.sysid.synthetic import step_record


def _csv(t, u, y, header="t,u,y", units=None) -> str:
    lines = [header] + ([units] if units else [])
    lines += [f"{a!r},{b!r},{c!r}" for a, b, c in zip(np.asarray(t).tolist(), np.asarray(u).tolist(),
                                                       np.asarray(y).tolist())]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def record():
    return step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=3)


# --- units row -------------------------------------------------------------------------------

@pytest.mark.parametrize("unit, scale", [("s", 1.0), ("ms", 1e3), ("us", 1e6), ("µs", 1e6), ("min", 1 / 60)])
def test_time_unit_of_the_units_row_is_applied(record, unit, scale):
    t, u, y = record
    rec = parse_step_csv(_csv(t * scale, u, y, units=f"{unit},V,V"))
    np.testing.assert_allclose(rec.t_s, t, rtol=1e-12)


@pytest.mark.parametrize("unit, to_volts", [("V", 1.0), ("mV", 1e-3), ("RPM", 1 / 200.0),
                                            ("rad/s", 60.0 / (2 * math.pi) / 200.0)])
def test_output_unit_of_the_units_row_is_applied(record, unit, to_volts):
    t, u, y = record
    rec = parse_step_csv(_csv(t, u, y / to_volts, units=f"s,V,{unit}"))
    np.testing.assert_allclose(rec.y_v, y, rtol=1e-12)


def test_millivolt_input_is_converted(record):
    t, u, y = record
    rec = parse_step_csv(_csv(t, u * 1000.0, y, units="s,mV,V"))
    np.testing.assert_allclose(rec.u_v, u, rtol=1e-12)


@pytest.mark.parametrize("units, role", [("s,V,degC", "output"), ("fortnight,V,V", "time"), ("s,%,V", "input")])
def test_unknown_unit_in_the_units_row_is_refused(record, units, role):
    t, u, y = record
    with pytest.raises(InputError, match=rf"units row .* {role} column .*accepted units"):
        parse_step_csv(_csv(t, u, y, units=units))


def test_ms_record_identifies_the_same_model_as_seconds(record):
    t, u, y = record
    a = identify(*(lambda r: (r.t_s, r.u_v, r.y_v))(parse_step_csv(_csv(t, u, y, units="s,V,V"))))
    b = identify(*(lambda r: (r.t_s, r.u_v, r.y_v))(parse_step_csv(_csv(t * 1e3, u, y, units="ms,V,V"))))
    assert b.model.time_constant_s == pytest.approx(a.model.time_constant_s, rel=1e-6)


# --- encodings and size -----------------------------------------------------------------------

@pytest.mark.parametrize("codec", ["utf-8", "utf-8-sig", "utf-16", "utf-16-le", "utf-16-be"])
def test_encodings_decode_to_the_same_text(record, codec):
    text = _csv(*record)
    assert decode_csv_bytes(text.encode(codec)) == text


def test_binary_data_is_refused_with_a_hint():
    with pytest.raises(InputError, match="NUL bytes.*CSV UTF-8"):
        decode_csv_bytes(bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8)) + b"\x00\x01")


def test_reading_is_bounded(tmp_path, monkeypatch, record):
    path = tmp_path / "big.csv"
    path.write_text(_csv(*record))
    monkeypatch.setattr(csvload, "MAX_CSV_BYTES", 1000)
    with pytest.raises(InputError, match="larger than"):
        read_step_csv(path)


# --- warnings ---------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_flat_plateau_is_flagged_at_any_level(seed):
    rng = np.random.default_rng(seed)
    k, tc, lag = rng.uniform(0.5, 2.0), rng.uniform(0.1, 0.6), rng.uniform(0.0, 0.05)
    t, u, y = step_record(k, tc, lag, noise_v=0.01, seed=seed)
    level = float(np.quantile(y, rng.uniform(0.6, 0.95)))  # clipped well inside ±10 V, in the noise or not
    clipped = np.minimum(y, level)
    assert diagnostics.flat_plateau(t, y) is None
    text = diagnostics.flat_plateau(t, clipped)
    assert text is not None and f"{level:.6g} V" in text and "clipped" in text
    down = -y  # a response going down, clipped from below
    assert "minimum" in diagnostics.flat_plateau(t, np.maximum(down, float(np.quantile(down, 0.2))))


@pytest.mark.parametrize("seed", range(6))
def test_quantised_noisy_record_is_not_a_plateau(seed):
    # A 12- to 16-bit converter on ±10 V repeats codes, but a noisy record does not sit on its max.
    rng = np.random.default_rng(100 + seed)
    lsb_v = 20.0 / 2 ** int(rng.choice([12, 14, 16]))
    t, u, y = step_record(rng.uniform(0.5, 2.0), rng.uniform(0.1, 0.8), rng.uniform(0.0, 0.05),
                          noise_v=rng.uniform(0.001, 0.03), seed=seed, duration=rng.uniform(3.0, 10.0))
    assert diagnostics.flat_plateau(t, np.round(y / lsb_v) * lsb_v) is None


def test_noise_free_rest_is_not_a_plateau():
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.0, ripple_fraction=0.0, ripple_floor_v=0.0,
                          jitter_s=0.0, offset_v=0.0, seed=1, duration=20.0)
    assert diagnostics.flat_plateau(t, np.round(y, 3)) is None


def test_output_beyond_the_range_is_not_called_clipping(record):
    t, u, y = record
    text = diagnostics.clipped_output(y * 200.0, 10.0)  # RPM given as if volts
    assert "exceeds the converter range" in text and "clipped" not in text
    assert "clipped" in diagnostics.clipped_output(np.clip(y * 20.0, -10.0, 10.0), 10.0)


def test_lower_and_upper_search_bounds_are_flagged():
    assert "lower search bound" in diagnostics.at_bound(0.004, (0.004, 10.0), "T")
    assert "lower search bound" in diagnostics.at_bound(0.0079, (0.004, 10.0), "T")
    assert diagnostics.at_bound(0.0081, (0.004, 10.0), "T") is None
    assert "search bound 10" in diagnostics.at_bound(10.0, (0.004, 10.0), "T")
    assert diagnostics.at_bound(0.5, (0.004, 10.0), "T") is None
    assert diagnostics.at_bound(0.0, (0.0, 1.0), "L") is None  # L = 0 is physical, not a search bound


def test_one_sample_blip_on_the_last_row_does_not_mean_unsettled(record):
    t, u, y = record
    model = FopdtModel(0.946, 0.4425, 0.0325)
    blip = u.copy()
    blip[-1] = 0.0
    assert diagnostics.unsettled_record(t, blip, model) is None
    short = t < 0.7  # a real step 0.2 s before the end
    assert "before the response settles" in diagnostics.unsettled_record(t[short], u[short], model)


# --- model files ------------------------------------------------------------------------------

def _model_file(tmp_path, **values):
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"schema": MODEL_SCHEMA, "K": 0.946, "T": 0.4425, "L": 0.0325, **values}))
    return path


@pytest.mark.parametrize("value", ["0.946", True, None, [0.9], {"v": 1}])
def test_model_numbers_must_be_json_numbers(tmp_path, value):
    with pytest.raises(InputError, match="must be a JSON number"):
        load_model_file(_model_file(tmp_path, K=value))


def test_deep_nesting_and_huge_integers_are_refused(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text('{"schema": "servotune.model/1", "x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(InputError, match="nested 100001 levels"):
        read_json(path, MODEL_SCHEMA)
    path.write_text('{"schema": "servotune.model/1", "x": ' + "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH + "}")
    with pytest.raises(InputError, match="nested"):
        read_json(path, MODEL_SCHEMA)
    path.write_text('{"schema": "servotune.model/1", "K": 1' + "0" * 5000 + ', "T": 1, "L": 0}')
    with pytest.raises(InputError):
        load_model_file(path)


@pytest.mark.parametrize("values, message", [
    ({"K": -0.946}, "allow-negative-gain"), ({"K": 1e308}, "outside"), ({"K": 1e-9}, "outside"),
    ({"T": 1e-300}, "T = 1e-300 s is outside"), ({"T": 1e12}, "outside"), ({"L": 1e9}, "above"),
])
def test_implausible_models_are_refused_with_the_range(tmp_path, values, message):
    with pytest.raises(InputError, match=message):
        load_model_file(_model_file(tmp_path, **values))


def test_ranges_follow_the_sample_time():
    model = FopdtModel(1.0, 0.002, 0.0)
    assert check_plausible(model, 0.01) == []  # T = Ts/5 is inside [Ts/10, 10^4·Ts]
    with pytest.raises(ValueError, match="outside"):
        check_plausible(model, 0.1)
    with pytest.raises(ValueError):
        check_plausible(FopdtModel(GAIN_RANGE[1] * 1.5, 1.0, 0.0))


def test_delay_dominant_model_warns_and_negative_gain_is_accepted_when_asked():
    lagged = FopdtModel(0.946, 0.4425, DELAY_DOMINANT_RATIO * 0.4425 * 1.1)
    assert any("delay-dominant" in w for w in check_plausible(lagged))
    assert check_plausible(FopdtModel(0.946, 0.4425, 0.0325)) == []
    assert any("reverse-acting" in w for w in check_plausible(FopdtModel(-0.946, 0.4425, 0.0325),
                                                              allow_negative_gain=True))


def test_negative_gain_is_identified_with_a_warning(record):
    t, u, y = record
    result = identify(t, u, -y)
    assert result.model.gain == pytest.approx(-identify(t, u, y).model.gain, rel=1e-6)
    assert any("K = " in w and "< 0" in w and "--allow-negative-gain" in w for w in result.warnings)
    assert not any("< 0" in w for w in identify(t, u, y).warnings)


def test_units_row_decides_over_the_header(record):
    t, u, y = record
    rec = parse_step_csv(_csv(t, u, y, header="Time (s),Voltage (V),Speed (RPM)", units="s,V,V"))
    np.testing.assert_allclose(rec.y_v, y, rtol=1e-12)  # volts, as the units row says
    rec = parse_step_csv(_csv(t, u, 200.0 * y, header="Time (s),Voltage (V),Speed (RPM)"))
    np.testing.assert_allclose(rec.y_v, y, rtol=1e-12)  # no units row: the header's RPM
