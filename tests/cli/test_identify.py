"""``servotune identify``: the CLI contract, clean errors (exit 2, one ``error:`` line, no
traceback, no file touched), and property tests feeding random and malformed CSVs."""

import json
import os
import string
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from servotune.cli import main
from servotune.kernel.model_file import load_model_file
from tests.sysid.synthetic import DATA, ROOT, step_record

CONTRACT_KEYS = ("K", "T", "L", "offset", "fit_percent", "std", "ci95", "method", "n_samples", "warnings")


def _run(capsys, *argv):
    code = main(["identify", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def _write_record(path, t, u, y, header="t,u,y"):
    path.write_text(header + "\n" + "\n".join(f"{a:.5f},{b:.5f},{c:.6f}" for a, b, c in zip(t, u, y)) + "\n")
    return path


def test_json_contract_on_bundled_step(capsys):
    code, out, err = _run(capsys, DATA / "ce110_step.csv", "--json")
    assert code == 0 and err == ""
    report = json.loads(out)
    for key in CONTRACT_KEYS:
        assert key in report
    for key in ("K", "T", "L"):
        assert isinstance(report["std"][key], float)
        assert len(report["ci95"][key]) == 2
    assert report["method"] == "lsq" and report["n_samples"] == 501
    assert report["K"] == pytest.approx(0.946, rel=0.01)


def test_out_file_is_a_model_file_with_the_same_object(tmp_path, capsys):
    target = tmp_path / "model.json"
    code, out, _ = _run(capsys, DATA / "ce110_staircase.csv", "--json", "-o", target)
    assert code == 0
    printed = json.loads(out)
    model, data = load_model_file(target)
    assert data["schema"] == "servotune.model/2"  # /2 since the rig key (issue 22)
    assert {k: v for k, v in data.items() if k != "schema"} == printed
    assert model.dead_time_s == pytest.approx(0.0325, abs=0.003)


def test_rpm_file_with_factor_and_plot(tmp_path, capsys):
    png = tmp_path / "fit.png"
    code, out, err = _run(capsys, DATA / "ce110_step_down_rpm.csv", "--rpm-per-volt", 200, "--plot", png)
    assert code == 0 and err == ""  # factor given: no conversion warning
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "K      = 0.94" in out


def test_classical_method_by_flag(capsys):
    code, out, _ = _run(capsys, DATA / "ce110_step.csv", "--method", "smith", "--json")
    assert code == 0 and json.loads(out)["method"] == "smith"


def test_runtime_log_columns_read_as_they_are(tmp_path, capsys):
    t, u, y = step_record(0.946, 0.4425, 0.0325, 0.0, 1.0, noise_v=0.004, seed=8)
    log = tmp_path / "run.csv"
    rows = [f"{a:.6f},1.0,{c:.6f},{b:.6f},0,{0.05 + 0.01 * (k % 3):.3f}" for k, (a, b, c) in enumerate(zip(t, u, y))]
    log.write_text("t,r,y,u,late,cycle_ms\n" + "\n".join(rows) + "\n")
    for extra in ([], ["--time", "t", "--input", "u", "--output", "y"]):
        code, out, _ = _run(capsys, log, "--json", *extra)
        report = json.loads(out)
        assert code == 0 and report["source"]["columns"] == {"time": "t", "input": "u", "output": "y"}
        assert report["L"] == pytest.approx(0.0325, abs=0.003)


def test_warning_goes_to_stderr_and_json(tmp_path, capsys):
    t, u, y = step_record(1.0, 1.0, 0.05, t_step=0.5, duration=1.5, noise_v=0.005, seed=1)
    code, out, err = _run(capsys, _write_record(tmp_path / "short.csv", t, u, y), "--json")
    assert code == 0
    assert any("settles" in w for w in json.loads(out)["warnings"])
    assert err.startswith("warning: ") and "settles" in err


@pytest.mark.parametrize("case", ["missing-file", "bad-column", "bad-method", "bad-cell", "bad-rpm", "bad-plot-name"])
def test_errors_exit_2_with_one_line_and_leave_out_file_untouched(tmp_path, capsys, case):
    good = _write_record(tmp_path / "good.csv", *step_record(1.0, 0.3, 0.03, noise_v=0.01, seed=1))
    bad = tmp_path / "bad.csv"
    bad.write_text(good.read_text() + "9.99,x,1\n")
    target = tmp_path / "model.json"
    target.write_text("precious")
    argv = {
        "missing-file": [tmp_path / "nope.csv"],
        "bad-column": [good, "--output", "speed"],
        "bad-method": [good, "--method", "arx"],
        "bad-cell": [bad],
        "bad-rpm": [good, "--rpm-per-volt", "0"],
        "bad-plot-name": [good, "--plot", tmp_path / "fit.pdf"],
    }[case]
    parse_error = case in ("bad-method", "bad-rpm")  # argparse checks choices and ranges
    with pytest.raises(SystemExit) if parse_error else _no_exit() as _:
        code, out, err = _run(capsys, *argv, "-o", target)
    if parse_error:  # still one error line and exit 2
        assert _.value.code == 2
        err = capsys.readouterr().err
    else:
        assert code == 2 and out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert target.read_text() == "precious"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".model.json")] == []


class _no_exit:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_real_subprocess_exit_code_and_single_error_line(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "servotune", "identify", str(empty), "--json"],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert "empty file" in proc.stderr


# --- property tests -------------------------------------------------------------------------

_cell = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(lambda v: repr(float(v))),
    st.integers(-10**6, 10**6).map(str),
    st.text(alphabet=string.ascii_letters + string.digits + " .,-+eE\"'", max_size=8),
    st.sampled_from(["", "nan", "inf", "-inf", "NA", "1,5", "1e400", "0x10", "t", "u", "y"]),
)


@st.composite
def _random_csv(draw):
    n_cols = draw(st.integers(1, 5))
    n_rows = draw(st.integers(0, 45))
    sep = draw(st.sampled_from([",", ";", "\t", " "]))
    rows = [sep.join(draw(st.lists(_cell, min_size=n_cols, max_size=n_cols))) for _ in range(n_rows)]
    if draw(st.booleans()):
        rows.insert(0, sep.join(draw(st.lists(st.sampled_from(["t", "u", "y", "time", "speed", "x", ""]),
                                              min_size=n_cols, max_size=n_cols))))
    if draw(st.booleans()):
        rows.insert(draw(st.integers(0, len(rows))), draw(st.sampled_from(["# c", "% c", "// c", ""])))
    return "\n".join(rows)


@st.composite
def _plausible_csv(draw):
    """Numeric records with random structure: lengths, steps, noise, glitches, format."""
    n = draw(st.integers(15, 120))
    dt = draw(st.sampled_from([0.001, 0.01, 0.05]))
    t = np.arange(n) * dt
    if draw(st.booleans()):
        t = t + np.array(draw(st.lists(st.floats(-0.6 * dt, 0.6 * dt), min_size=n, max_size=n)))
    levels = draw(st.lists(st.floats(-12, 12, allow_nan=False), min_size=1, max_size=4))
    u = np.array([levels[min(int(k * len(levels) / n), len(levels) - 1)] for k in range(n)])
    gain = draw(st.floats(-3, 3, allow_nan=False))
    tau = draw(st.floats(0.001, 2.0))
    y = gain * u * (1 - np.exp(-t / tau)) + np.array(draw(st.lists(st.floats(-0.5, 0.5), min_size=n, max_size=n)))
    if draw(st.booleans()):
        y[draw(st.integers(0, n - 1))] = draw(st.sampled_from([np.nan, np.inf, 1e30, -1e30]))
    sep, dec = draw(st.sampled_from([(",", "."), (";", ","), ("\t", "."), (";", ".")]))
    fmt = lambda v: (f"{v:.6g}").replace(".", dec)  # noqa: E731
    lines = [sep.join(["t", "u", "y"])] + [sep.join(map(fmt, r)) for r in zip(t, u, y)]
    return "\n".join(lines)


def _check_outcome(tmp_path, capsys, text, method="lsq"):
    path = tmp_path / "random.csv"
    path.write_text(text)
    code = main(["identify", str(path), "--json", "--method", method])
    out, err = capsys.readouterr()
    assert code in (0, 2)
    if code == 0:
        report = json.loads(out)
        assert all(k in report for k in CONTRACT_KEYS)
        assert np.isfinite([report["K"], report["T"], report["L"]]).all() and report["T"] > 0 and report["L"] >= 0
    else:
        assert out == "" and err.startswith("error: ") and err.count("\n") == 1


_SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_SETTINGS
@given(text=_random_csv())
def test_random_text_gives_model_or_clean_error(tmp_path, capsys, text):
    _check_outcome(tmp_path, capsys, text)


@_SETTINGS
@given(text=_plausible_csv(), method=st.sampled_from(["lsq", "smith", "sk", "tangent", "area"]))
def test_random_records_give_model_or_clean_error(tmp_path, capsys, text, method):
    _check_outcome(tmp_path, capsys, text, method)


_t60 = np.arange(60) * 0.01
_step60 = np.where(_t60 > 0.2, 1.0, 0.0)
_lag60 = np.where(_t60 > 0.25, 1 - np.exp(-(_t60 - 0.25) / 0.1), 0.0)
EXTREME = {
    "huge": (_t60, 1e300 * _step60, 1e300 * _lag60),
    "tiny": (_t60, 1e-300 * _step60, 1e-300 * _lag60),
    "spike": (_t60, _step60, np.where(np.arange(60) == 30, 1e200, _lag60)),
    "nanoseconds": (_t60 * 1e-9, _step60, _lag60),
    "astronomic-time": (_t60 * 1e12, _step60, _lag60),
    "negative-gain": (_t60, _step60, -_lag60),
}


@pytest.mark.parametrize("case", list(EXTREME))
@pytest.mark.parametrize("method", ["lsq", "smith", "area"])
def test_extreme_values_give_model_or_one_clean_line_and_no_numpy_warnings(tmp_path, capsys, case, method):
    import warnings

    t, u, y = EXTREME[case]
    path = tmp_path / f"{case}.csv"
    path.write_text("t,u,y\n" + "\n".join(f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main(["identify", str(path), "--json", "--method", method])
    out, err = capsys.readouterr()
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
    assert code in (0, 2)
    if code == 2:
        assert err.startswith("error: ") and err.count("\n") == 1
    else:
        report = json.loads(out)
        assert np.isfinite([report["K"], report["T"], report["L"]]).all()
        if method == "lsq" and case in ("nanoseconds", "astronomic-time", "negative-gain", "tiny"):
            scale = {"nanoseconds": 1e-9, "astronomic-time": 1e12}.get(case, 1.0)
            assert report["K"] == pytest.approx(-1.0 if case == "negative-gain" else 1.0, rel=1e-3)
            assert report["T"] == pytest.approx(0.1 * scale, rel=1e-3)
