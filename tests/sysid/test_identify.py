"""identify(): the bundled data meet the targets; the result round-trips through the model
file; data that fit but should not be trusted come with a warning."""

import json

import numpy as np
import pytest

from servotune.kernel.errors import InputError
from servotune.kernel.model_file import load_model_file
from servotune.sysid.csvload import read_step_csv
from servotune.sysid.identify import METHODS, IdentificationResult, fit_percent, identify
from tests.sysid.synthetic import DATA, generator, step_record

TRUTH = generator().TRUTH
BUNDLED = ["ce110_step.csv", "ce110_staircase.csv", "ce110_step_down_rpm.csv"]


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_data_within_targets(name):
    rec = read_step_csv(DATA / name)
    r = identify(rec.t_s, rec.u_v, rec.y_v)
    assert r.model.gain == pytest.approx(TRUTH["K"], rel=0.01)
    assert r.model.time_constant_s == pytest.approx(TRUTH["T"], rel=0.03)
    assert abs(r.model.dead_time_s - TRUTH["L"]) <= 0.003
    assert r.fit_percent > 90
    assert not r.warnings
    for key in ("K", "T", "L"):  # the truth inside the reported 95 % interval
        lo, hi = r.ci95[key]
        assert lo <= TRUTH[key] <= hi


def test_bundled_generator_is_deterministic(tmp_path):
    generator().main(tmp_path)
    for name in BUNDLED:
        assert (tmp_path / name).read_bytes() == (DATA / name).read_bytes()


@pytest.mark.parametrize("method", METHODS)
def test_every_method_gives_model_with_uncertainty(method):
    t, u, y = step_record(0.946, 0.4425, 0.0325, 0.5, 1.5, noise_v=0.005, seed=5)
    r = identify(t, u, y, method=method)
    assert r.method == method and r.n_samples == t.size
    assert r.model.gain == pytest.approx(0.946, rel=0.02)
    for key in ("K", "T", "L"):
        assert r.std[key] > 0
        lo, hi = r.ci95[key]
        inside = lo <= getattr(r.model, {"K": "gain", "T": "time_constant_s", "L": "dead_time_s"}[key]) <= hi
        # A noise-biased classical estimate may fall outside its bootstrap interval; then it must say so.
        assert inside or any("outside its own bootstrap" in w and key in w for w in r.warnings)


def test_result_dict_and_model_file_round_trip(tmp_path):
    t, u, y = step_record(1.2, 0.3, 0.02, noise_v=0.01, seed=2)
    r = identify(t, u, y)
    d = r.to_dict()
    for key in ("K", "T", "L", "offset", "fit_percent", "std", "ci95", "method", "n_samples", "warnings"):
        assert key in d
    assert set(d["std"]) >= {"K", "T", "L"} and set(d["ci95"]) >= {"K", "T", "L"}
    json.dumps(d, allow_nan=False)
    path = tmp_path / "m.json"
    r.write(path)
    model, data = load_model_file(path)
    assert model == r.model and data["schema"] == "servotune.model/2"  # /2 since the rig key (issue 22)
    back = IdentificationResult.read(path)
    assert back.model == r.model and back.std == r.std and back.fit_percent == r.fit_percent
    assert back.ci95 == {k: tuple(v) for k, v in r.ci95.items()}


def test_fit_percent_is_matlab_compare():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, 1.5)) == pytest.approx(0.0)


def test_clipped_output_is_warned():
    t, u, y = step_record(2.0, 0.3, 0.03, 1.0, 5.5, noise_v=0.005, seed=1)
    r = identify(t, u, np.clip(y, -10.0, 10.0))
    assert any("clipped" in w for w in r.warnings)


def test_record_ending_before_settling_is_warned():
    t, u, y = step_record(1.0, 1.0, 0.05, t_step=0.5, duration=1.5, noise_v=0.005, seed=1)
    r = identify(t, u, y)
    assert any("before the response settles" in w for w in r.warnings)
    t, u, y = step_record(1.0, 0.2, 0.05, t_step=0.5, duration=2.5, noise_v=0.005, seed=1)
    assert not any("settles" in w for w in identify(t, u, y).warnings)


def test_delay_at_search_bound_is_warned():
    t, u, y = step_record(1.0, 0.2, 0.12, noise_v=0.005, seed=1)
    r = identify(t, u, y, dead_time_max_s=0.05)
    assert r.model.dead_time_s == pytest.approx(0.05)
    assert any("L = " in w and "search bound" in w for w in r.warnings)


def test_poor_fit_is_warned():
    t, u, y = step_record(1.0, 0.2, 0.03, noise_v=0.8, seed=1)
    r = identify(t, u, y)
    assert r.fit_percent < 75
    assert any("poor fit" in w for w in r.warnings)


@pytest.mark.parametrize("kwargs,message", [({"method": "arx"}, "unknown method"),
                                            ({"dead_time_max_s": -1.0}, "positive")])
def test_bad_arguments(kwargs, message):
    t, u, y = step_record(1.0, 0.2, 0.03, noise_v=0.01, seed=1)
    with pytest.raises(InputError, match=message):
        identify(t, u, y, **kwargs)


def test_output_that_does_not_respond_is_refused_or_flagged():
    # Output unrelated to the input: either a clean refusal or a model flagged as a poor fit.
    rng = np.random.default_rng(0)
    t = np.arange(200) * 0.01
    u = np.where(t > 0.5, 1.0, 0.0)
    try:
        r = identify(t, u, rng.normal(size=t.size))
    except InputError:
        return
    assert any("poor fit" in w for w in r.warnings)


@pytest.mark.parametrize("time_scale,amplitude", [(1e-9, 1.0), (1e9, 1.0), (1.0, 1e-200), (1.0, 1e100), (1e-6, 1e6)])
def test_results_do_not_depend_on_units(time_scale, amplitude):
    """The fit works in units of the record: the same data in nanoseconds or in 1e100s of volts
    give the same model, scaled, and the same relative uncertainty."""
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.005, seed=12)
    ref = identify(t, u, y)
    r = identify(t * time_scale, u * amplitude, y * amplitude)
    assert r.model.gain == pytest.approx(ref.model.gain, rel=1e-6)
    assert r.model.time_constant_s == pytest.approx(ref.model.time_constant_s * time_scale, rel=1e-6)
    assert r.model.dead_time_s == pytest.approx(ref.model.dead_time_s * time_scale, rel=1e-5)
    assert r.std["T"] / r.model.time_constant_s == pytest.approx(ref.std["T"] / ref.model.time_constant_s, rel=1e-4)
    assert r.fit_percent == pytest.approx(ref.fit_percent, abs=1e-6)


def test_absurd_magnitudes_are_refused():
    t, u, y = step_record(1.0, 0.2, 0.03, noise_v=0.01, seed=1)
    with pytest.raises(InputError, match="beyond any time, voltage or speed"):
        identify(t, u, y * 1e200)
