"""servotune.autotune and ``servotune autotune``: model sets, the orchestration, roll-back, signals, bad input.

The default-suite tests inject a cheap designer (the Kuhn PID mapped onto the PIDNN, softened for
the robust stage): they test the orchestration — experiments, closed-loop identification,
narrowing, the improvement rule, roll-back, 0 V at every end — never the designs' quality. The
slow test runs the real designs on the 8 corner plants (``bench/autotune.py`` prints the table).
"""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from servotune.autotune import (
    AutotuneSettings,
    ModelBox,
    RigStepFailed,
    autotune,
    narrowed_box,
    run_metrics,
    widened_box,
)
from servotune.autotune_report import write_report
from servotune.cli import main
from servotune.design.kuhn import kuhn_pid
from servotune.kernel.controller_file import controller_to_dict, load_controller_file
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pidnn import PidnnController
from servotune.runtime.backends import SimBackend
from servotune.sysid.records import read_step_record

# Short segments and few covariance draws: the orchestration, not the figures, is under test.
FAST = AutotuneSettings(segment_s=3.0, closed_loop_noise_draws=8, max_iterations=3)


def kuhn_designer(model, box, robust, settings, progress=None):  # noqa: ARG001 - the designer signature
    """The Kuhn PID on the PIDNN: half its gains for the robust stage; 3 × Kp, 1.5 × Ki for the
    nominal one (faster on a known plant: a clear improvement for the orchestration to see)."""
    g = kuhn_pid(model)
    fp, fi, fd = (0.5, 0.5, 0.5) if robust else (3.0, 1.5, 1.0)
    u = settings.u_limit_v
    ctrl = PidnnController.from_pid(g.kp * fp, g.ki * fi, g.kd * fd, settings.sample_time_s, u_min_v=-u, u_max_v=u)
    return ctrl, controller_to_dict(ctrl, "pidnn", model)


def sim_factory(truth, noise_rpm=0.5, seed=7):
    return lambda i: SimBackend(truth, 0.01, noise_rpm=noise_rpm, seed=seed + i)


# ---------------------------------------------------------------------------------------------
# Model sets


def test_widened_box_contains_the_intervals_widened_by_the_margin():
    rng = np.random.default_rng(3)
    for _ in range(20):
        k, t, lag = rng.uniform(0.5, 2.0), rng.uniform(0.1, 1.0), rng.uniform(0.005, 0.1)
        centre = FopdtModel(k, t, lag)
        half = rng.uniform(0.0, 0.05, 3) * np.array([k, t, lag])
        ci = {p: (v - h, v + h) for p, v, h in zip("KTL", (k, t, lag), half)}
        margin = tuple(rng.uniform(0.0, 0.3, 3))
        box = widened_box(centre, ci, margin)
        for (p, v), h, m in zip(zip("KTL", (k, t, lag)), half, margin):
            lo, hi = box.intervals[p]
            assert hi == pytest.approx(v + h + m * v)
            assert lo == pytest.approx(max(v - h - m * v, 0.0 if p == "L" else 1e-3 * v))
        models = box.models()
        assert models[0] == centre and len(models) == 9
        assert all(box.contains(m) for m in models)


def test_narrowed_box_is_the_intersection_and_reports_no_overlap():
    a = ModelBox(FopdtModel(1.0, 0.5, 0.03), {"K": (0.9, 1.1), "T": (0.4, 0.6), "L": (0.02, 0.04)})
    b = ModelBox(FopdtModel(1.05, 0.45, 0.035), {"K": (1.0, 1.2), "T": (0.3, 0.5), "L": (0.03, 0.05)})
    box, overlap = narrowed_box(a, b)
    assert overlap
    assert box.intervals == {"K": (1.0, 1.1), "T": (0.4, 0.5), "L": (0.03, 0.04)}
    assert box.centre == b.centre
    # A centre outside the intersection is clipped into it.
    c = ModelBox(FopdtModel(1.15, 0.45, 0.035), b.intervals)
    assert narrowed_box(a, c)[0].centre.gain == 1.1
    far = ModelBox(FopdtModel(2.0, 0.5, 0.03), {"K": (1.9, 2.1), "T": (0.4, 0.6), "L": (0.02, 0.04)})
    box, overlap = narrowed_box(a, far)
    assert not overlap and box is far


def test_settings_refuse_nonsense():
    for bad in ({"setpoint_rpm": -1.0}, {"band_percent": 0.0}, {"max_iterations": 0}, {"first_margin": (0.1, 0.1)},
                {"overshoot_ceiling_percent": float("nan")}, {"u_limit_v": 12.0}, {"improvement": 1.0}):
        with pytest.raises(ValueError):
            AutotuneSettings(**bad)


# ---------------------------------------------------------------------------------------------
# Noise-separated metrics


def _pid_run(truth, gains_scale, settings):
    """A Kuhn-PID PIDNN (gains scaled) on ``truth`` over the profile, noise-free: (t, r, y, u), y."""
    from servotune.kernel.simulate import simulate_closed_loop

    g = kuhn_pid(truth)
    ctrl = PidnnController.from_pid(g.kp * gains_scale, g.ki * gains_scale, g.kd, settings.sample_time_s)
    clean = simulate_closed_loop(ctrl, truth, settings.profile())
    return (clean.t_s, clean.r_v, clean.y_v, clean.u_v), clean.y_v


def _noisy_log(clean, sigma_rpm, seed):
    t, r, y, u = clean
    return t, r, y + sigma_rpm / 200.0 * np.random.default_rng(seed).standard_normal(y.size), u


def test_separated_metrics_equal_the_raw_ones_without_noise():
    settings = AutotuneSettings(segment_s=3.0)
    rng = np.random.default_rng(21)
    for _ in range(4):
        truth = FopdtModel(*(float(v) for v in rng.uniform((0.6, 0.2, 0.01), (1.8, 0.9, 0.08))))
        clean, y = _pid_run(truth, float(rng.uniform(0.8, 2.0)), settings)
        raw = run_metrics(clean, truth, settings)
        sep = run_metrics(clean, truth, settings, fitted_y=y)
        assert sep.noise_rpm == 0.0 and raw.noise_rpm is None
        assert sep.worst_ratio == raw.worst_ratio and sep.overshoot_percent == pytest.approx(raw.overshoot_percent)
        assert sep.raw_worst_ratio == raw.worst_ratio


def test_separated_metrics_remove_white_noise_and_measure_its_level():
    """Seeded random plants and gains: the logged output is the clean one plus white noise, and the
    fit's output is the clean one (a perfect model): the separated metrics are the clean ones, the
    raw overshoot is inflated by the noise, and the noise level is measured to within 10 %."""
    settings = AutotuneSettings(segment_s=3.0)
    rng = np.random.default_rng(22)
    inflated = 0
    for i in range(6):
        truth = FopdtModel(*(float(v) for v in rng.uniform((0.6, 0.2, 0.01), (1.8, 0.9, 0.08))))
        clean, y = _pid_run(truth, float(rng.uniform(0.8, 2.0)), settings)
        sigma = float(rng.uniform(0.3, 1.5))
        log = _noisy_log(clean, sigma, 100 + i)
        ref = run_metrics(clean, truth, settings)
        sep = run_metrics(log, truth, settings, fitted_y=y)
        assert sep.noise_rpm == pytest.approx(sigma, rel=0.1)
        assert sep.overshoot_percent == pytest.approx(ref.overshoot_percent, abs=1e-9)
        assert sep.worst_ratio == pytest.approx(ref.worst_ratio)
        assert sep.raw_overshoot_percent >= ref.overshoot_percent
        inflated += sep.raw_overshoot_percent > ref.overshoot_percent + 0.3
    assert inflated >= 4  # the noise's peaks do read as overshoot in the raw log


def test_separated_metrics_keep_a_response_the_model_misses():
    """A fit that misses the overshoot (its output clipped at the set-point) does not hide it: the
    separated overshoot is the logged one less the noise allowance."""
    from servotune.autotune import NOISE_SIGMAS
    from servotune.design.metrics import segment_metrics

    settings = AutotuneSettings(segment_s=3.0)
    truth = PAPER_MODEL
    clean, y = _pid_run(truth, 4.0, settings)  # four times Kuhn's gains: it overshoots
    ref = run_metrics(clean, truth, settings)
    assert ref.overshoot_percent > 5.0
    t, r, _, u = clean
    # The fit's output without any overshoot: past the set-point, in the direction of the last step, cut.
    change = np.sign(np.diff(r, prepend=0.0))
    direction = change[np.maximum.accumulate(np.where(change != 0, np.arange(r.size), 0))]
    fitted = np.where(direction * (y - r) > 0, r, y)
    assert max(s.overshoot_percent or 0.0 for s in segment_metrics(t, r, fitted, u, settings.profile(), truth)) == 0.0
    log = _noisy_log(clean, 0.5, 5)
    sep = run_metrics(log, truth, settings, fitted_y=fitted)
    allowance = 100 * NOISE_SIGMAS * sep.noise_rpm / settings.setpoint_rpm
    assert sep.overshoot_percent >= sep.raw_overshoot_percent - allowance - 1e-9
    assert sep.overshoot_percent > 0.8 * ref.overshoot_percent - allowance



def test_separated_settling_keeps_a_late_band_exit_the_model_misses():
    """The fit's output settles early, but the log leaves the band (by more than the noise
    allowance) 2.4 s into the second step: that step's separated settling time runs to the end of
    the excursion, as the log's does without noise."""
    settings = AutotuneSettings(segment_s=3.0)
    truth = PAPER_MODEL
    clean, y = _pid_run(truth, 1.5, settings)
    t, r, y_log, u = _noisy_log(clean, 0.5, 6)
    t0 = settings.segment_s  # the second (accelerating) step
    bump = (t >= t0 + 2.4) & (t < t0 + 2.5)
    y_log = y_log + np.where(bump, 0.05 * settings.setpoint_v, 0.0)  # 5 % of the step, 0.1 s
    ref = run_metrics(clean, truth, settings)
    sep = run_metrics((t, r, y_log, u), truth, settings, fitted_y=y)
    second = [s for s in ref.segments if s["kind"] == "setpoint"][1]
    assert second["settling_time_s"] < 2.0  # without the excursion the step settles well before it
    assert sep.worst_ratio >= 2.5 / second["bound_settling_time_s"] - 1e-9
    assert sep.noise_rpm == pytest.approx(0.5, rel=0.15)

# ---------------------------------------------------------------------------------------------
# The orchestration


def test_autotune_improves_then_stops_and_every_run_ends_at_zero(tmp_path):
    truth = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
    result = autotune(sim_factory(truth), FAST, tmp_path, designer=kuhn_designer)
    its = result.iterations
    assert 2 <= len(its) <= FAST.max_iterations
    assert its[0].design.stage == "robust" and all(it.design.stage == "nominal" for it in its[1:])
    # The step experiment steps between two moving levels: settled at (at least) the set-point, then at
    # twice the input; the fit starts shortly before the step, from the settled lower level.
    step = read_step_record(tmp_path / "step.csv", time="t", input="u", output="y")
    plan = result.step_identification["step_experiment"]
    before = (step.t_s >= plan["fit_from_s"]) & (step.t_s < plan["at_s"])
    low = step.y_v[before].mean()
    assert low >= 0.97 * FAST.setpoint_v and np.ptp(step.y_v[before]) < 0.03 * low
    assert plan["to_v"] == pytest.approx(2 * plan["from_v"])
    assert abs(step.y_v[-5:].mean() - 2 * low) < 0.03 * low
    ident = json.loads((tmp_path / "model_step.json").read_text())
    for p, v, tol in zip("KTL", (truth.gain, truth.time_constant_s, truth.dead_time_s), (0.01, 0.02, 0.05)):
        assert ident[p] == pytest.approx(v, rel=tol)
    # Every accepted run improved the mean ratio (against the newest plant estimate); the final one is the best.
    accepted = [it for it in its if it.outcome == "accepted"]
    assert accepted and result.final_index == accepted[-1].index
    ref = its[-1].fit_model
    means = [run_metrics(it.signals, ref, FAST, it.fitted_y).mean_ratio for it in accepted]
    assert means == sorted(means, reverse=True)
    assert its[-1].outcome.startswith("no improvement") or len(its) == FAST.max_iterations
    # The softened robust stage is slower than the nominal stage's gains: the second run is better.
    assert its[1].mean_ratio < its[0].mean_ratio
    for it in its:
        log = (tmp_path / it.log).read_text().splitlines()
        last_row = [line for line in log if line and not line.startswith("#")][-1].split(",")
        assert float(last_row[3]) == 0.0 and int(last_row[-1]) & 16  # the final 0 V write
        # The closed-loop estimate is close to the truth (its intervals' coverage over many seeds is
        # tested in tests/sysid/test_closed_loop.py).
        for v, tol, est in zip((truth.gain, truth.time_constant_s, truth.dead_time_s), (0.01, 0.02, 0.05),
                               (it.fit_model.gain, it.fit_model.time_constant_s, it.fit_model.dead_time_s)):
            assert est == pytest.approx(v, rel=tol)
        assert set(it.fit_ci95) == {"K", "T", "L"}
        # Each design set contains the plant (the margin covers the truth here).
        assert it.design.box.contains(truth)
    ctrl, data = load_controller_file(tmp_path / "controller.json")
    assert data["autotune"]["iteration"] == result.final_index
    write_report(result, tmp_path)
    summary = json.loads((tmp_path / "autotune.json").read_text())
    assert summary["schema"] == "servotune.autotune/1" and summary["final_iteration"] == result.final_index
    assert [i["outcome"] for i in summary["iterations"]] == [it.outcome for it in its]
    report = (tmp_path / "report.md").read_text()
    assert all(f"| {it.index} | {it.design.stage} |" in report for it in its)
    assert (tmp_path / "autotune.png").read_bytes()[:4] == b"\x89PNG"
    final = next(it for it in its if it.index == result.final_index)
    assert np.allclose(ctrl.weights, final.design.controller.weights)


class ChangingPlant:
    """A plant whose gain triples from the ``change_at``-th rig step on (an unmodelled change)."""

    def __init__(self, truth, change_at):
        self.truth, self.change_at = truth, change_at

    def __call__(self, i):
        m = self.truth if i < self.change_at else FopdtModel(3 * self.truth.gain, self.truth.time_constant_s,
                                                             self.truth.dead_time_s)
        return SimBackend(m, 0.01, noise_rpm=0.5, seed=11 + i)


def test_an_unsafe_run_rolls_back_to_the_last_verified_controller(tmp_path):
    # Steps 0, 1 (experiments) and 2 (run 1) on the plant; run 2 (step 3) on a plant of 3 × the gain,
    # where the nominal stage's gains overshoot far past the ceiling.
    result = autotune(ChangingPlant(PAPER_MODEL, 3), FAST, tmp_path, designer=kuhn_designer)
    its = result.iterations
    assert len(its) == 2
    assert its[1].raw_overshoot_percent > FAST.overshoot_ceiling_percent  # the ceiling is held on the raw peak
    assert its[1].outcome.startswith("unsafe") and "rolled back" in its[1].outcome
    assert result.final_index == 1
    _, data = load_controller_file(tmp_path / "controller.json")
    assert data["autotune"]["iteration"] == 1 and data["autotune"]["stage"] == "robust"


class InterruptingBackend(SimBackend):
    """Sends ``sig`` (SIGINT) to this process at its ``at``-th write, as Ctrl-C on the rig would."""

    at = 50
    sig = signal.SIGINT

    def write_u(self, u_v):
        super().write_u(u_v)
        if self.k == self.at:
            os.kill(os.getpid(), self.sig)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT],
                         ids=lambda s: s.name)
def test_a_signal_during_a_closed_loop_run_ends_it_at_zero_and_stops(tmp_path, monkeypatch, sig):
    monkeypatch.setattr(InterruptingBackend, "sig", sig)

    def factory(i):
        cls = InterruptingBackend if i == 2 else SimBackend
        return cls(PAPER_MODEL, 0.01, noise_rpm=0.5, seed=i)

    result = autotune(factory, FAST, tmp_path, designer=kuhn_designer)
    assert result.signal_number == sig
    assert len(result.iterations) == 1 and result.iterations[0].ended == "signal"
    assert result.final_index is None and not (tmp_path / "controller.json").exists()
    rows = [r for r in (tmp_path / "iter1_run.csv").read_text().splitlines() if r and not r.startswith("#")]
    assert float(rows[-1].split(",")[3]) == 0.0
    write_report(result, tmp_path)  # a stopped run has no metrics; the report says so
    assert "No controller ran safely" in (tmp_path / "report.md").read_text()


def test_ctrl_c_during_a_redesign_keeps_the_last_controller_that_ran(tmp_path):
    calls = []

    def designer(*args):
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return kuhn_designer(*args)

    result = autotune(sim_factory(PAPER_MODEL), FAST, tmp_path, designer=designer)
    assert result.signal_number == signal.SIGINT and "redesign 2" in result.stopped
    assert len(result.iterations) == 1 and result.final_index == 1
    assert load_controller_file(tmp_path / "controller.json")[1]["autotune"]["iteration"] == 1


def test_a_fault_in_the_probe_is_raised_before_any_design(tmp_path):
    class Dead(SimBackend):
        def read_y(self):
            return float("nan")

    called = []

    def designer(*a):
        called.append(a)
        return kuhn_designer(*a)

    with pytest.raises(RigStepFailed):
        autotune(lambda i: Dead(PAPER_MODEL, 0.01), FAST, tmp_path, designer=designer)
    assert not called


# ---------------------------------------------------------------------------------------------
# The command


@pytest.fixture()
def plant_file(tmp_path):
    path = tmp_path / "plant.json"
    write_model_file(path, PAPER_MODEL.to_dict())
    return path


@pytest.mark.parametrize("extra, text", [
    (["--setpoint", "-5"], "--setpoint"),
    (["--setpoint", "1000"], "full scale"),
    (["--setpoint", "200", "--band", "0"], "--band"),
    (["--setpoint", "200", "--margin", "10,10"], "--margin"),
    (["--setpoint", "200", "--max-iterations", "0"], "--max-iterations"),
    (["--setpoint", "200", "--u-limit", "20"], "--u-limit"),
    # Found after the probe: holding 900 RPM needs 4.8 V with the probe's K, beyond 95 % of the 5 V clamp
    # (600 RPM is tuned there: its profile's middle set-point is lowered to what the model set holds).
    (["--setpoint", "900", "--u-limit", "5"], "clamp"),
], ids=["negative", "full-scale", "band", "margin", "iterations", "u-limit", "unholdable"])
def test_bad_input_is_one_error_line(tmp_path, plant_file, capsys, extra, text):
    out = tmp_path / "out"
    rc = main(["autotune", "--backend", "sim", "--model", str(plant_file), "-o", str(out)] + extra)
    err = capsys.readouterr().err
    lines = err.splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert rc == 2 and len(errors) == 1 and text in errors[0], err
    assert all(line.startswith(("progress:", "error:")) for line in lines), err  # no traceback


def test_sim_needs_a_model_and_daq_refuses_sim_options(tmp_path, plant_file, capsys):
    assert main(["autotune", "--backend", "sim", "--setpoint", "200", "-o", str(tmp_path / "o")]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["autotune", "--backend", "daq", "--setpoint", "200", "--noise", "1", "-o", str(tmp_path / "o")]) == 2
    assert "--noise" in capsys.readouterr().err


def test_a_non_empty_out_folder_is_refused_and_left_alone(tmp_path, plant_file, capsys):
    out = tmp_path / "out"
    out.mkdir()
    keep = out / "report.md"
    keep.write_text("mine")
    rc = main(["autotune", "--backend", "sim", "--model", str(plant_file), "--setpoint", "200", "-o", str(out)])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    assert keep.read_text() == "mine" and sorted(os.listdir(out)) == ["report.md"]


def test_ctrl_c_in_the_probe_exits_130_at_zero(tmp_path, plant_file, capsys, monkeypatch):
    import servotune.runtime.backends

    monkeypatch.setattr(servotune.runtime.backends, "SimBackend", InterruptingBackend)
    out = tmp_path / "out"
    rc = main(["autotune", "--backend", "sim", "--model", str(plant_file), "--setpoint", "200", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 130 and "probe" in err and "0 V" in err
    rows = [r for r in (out / "probe.csv").read_text().splitlines() if r and not r.startswith("#")]
    assert float(rows[-1].split(",")[3]) == 0.0
    assert not (out / "controller.json").exists()


# ---------------------------------------------------------------------------------------------
# The targets on the 8 corner plants, with the real designs (minutes)


# Measured by bench/autotune.py with the same seeds (the results are deterministic): this corner
# misses the ratio target by the network's reach, not by the tuning (its decelerating step settles
# at 1.71× on the true plant without noise too; bench/heldout_bound.py at ratio 1.5 and 1 %
# overshoot: min s* 1.35 > 1 over converged starts).
MISSED = {"K+T-L+": "worst ratio 1.71 (noise-separated and without noise alike): out of the network's reach at "
                    "ratio 1.5 and 1 % overshoot (bench/heldout_bound.py: s* 1.35)"}
CORNERS = [(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]


def _corner_id(signs):
    return "K{}T{}L{}".format(*("+" if v > 0 else "-" for v in signs))


@pytest.mark.slow
@pytest.mark.parametrize("index, signs", [
    pytest.param(i, s, id=_corner_id(s), marks=[pytest.mark.xfail(strict=True, raises=AssertionError,
                                                                reason=MISSED[_corner_id(s)])]
                 if _corner_id(s) in MISSED else [])
    for i, s in enumerate(CORNERS)])
def test_corner_plants_reach_the_targets(tmp_path, index, signs):
    """Issue 14's targets: against the plant's own limit, the final controller's measured settling
    ratio <= 1.5 (the worst of the profile's three steps) and overshoot <= 1 %, in <= 5 closed-loop
    runs, no run above 5 % overshoot. Seeds as in bench/autotune.py."""
    truth = FopdtModel(PAPER_MODEL.gain * (1 + 0.2 * signs[0]), PAPER_MODEL.time_constant_s * (1 + 0.2 * signs[1]),
                       PAPER_MODEL.dead_time_s * (1 + 0.3 * signs[2]))
    settings = AutotuneSettings()
    result = autotune(sim_factory(truth, seed=1000 * (index + 1)), settings, tmp_path)
    its = result.iterations
    assert result.final_index is not None and len(its) <= 5
    assert all(it.raw_overshoot_percent <= 5.0 for it in its)  # the logged peaks, noise included
    final = next(it for it in its if it.index == result.final_index)
    # Against the plant's own limit, noise-separated (run_metrics with the closed-loop fit's output).
    measured = run_metrics(final.signals, truth, settings, final.fitted_y)
    assert measured.overshoot_percent <= 1.0
    assert measured.worst_ratio <= 1.5


def test_the_rig_path_on_the_fake_card(tmp_path, monkeypatch):
    """The daq backend (real nidaqmx package, fake card, virtual time): hardware-timed runs from
    rest after the 0 V pause, the card's output at 0 V after every step, and the plant identified
    behind it."""
    pytest.importorskip("nidaqmx")
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig
    from tests.runtime.fake_daqmx import FakeCard, VirtualClock, install

    truth = FopdtModel(PAPER_MODEL.gain * 1.1, PAPER_MODEL.time_constant_s * 0.9, PAPER_MODEL.dead_time_s)
    card = FakeCard(truth, clock=VirtualClock(), noise_rpm=0.5, seed=5)
    install(monkeypatch, card)
    outputs = []

    def factory(i):  # noqa: ARG001
        outputs.append(dict(card.ao))  # what the card drives before each rig step
        return DaqBackend(DaqConfig(), clock=card.clock)

    settings = AutotuneSettings(segment_s=3.0, closed_loop_noise_draws=8, max_iterations=2)
    result = autotune(factory, settings, tmp_path, designer=kuhn_designer, sleep=card.clock.sleep)
    assert len(result.iterations) == 2 and all(it.ended == "completed" for it in result.iterations)
    assert all(o in ({}, {"Dev1/ao0": 0.0}) for o in outputs) and card.ao == {"Dev1/ao0": 0.0}
    for it in result.iterations:
        for v, tol, est in zip((truth.gain, truth.time_constant_s, truth.dead_time_s), (0.02, 0.05, 0.1),
                               (it.fit_model.gain, it.fit_model.time_constant_s, it.fit_model.dead_time_s)):
            assert est == pytest.approx(v, rel=tol)
    assert result.final_index is not None and (tmp_path / "controller.json").exists()


# ---------------------------------------------------------------------------------------------
# Each rig step's final 0 V write, checked (issue 21)

RIG_STEPS = ["probe", "step experiment", "run 1", "run 2"]


class LostAtFinalZero:
    """The card is lost (-201003 on every write) from rig step ``target``'s final 0 V write on.

    The final write is the first 0 V write of the step after a non-zero one: the probe and the step
    experiment end at their step level, and the controllers here never write exactly 0 V.
    """

    def __init__(self, target):
        self.target, self.step, self.nonzero, self.lost = target, None, False, False

    def __call__(self, card, value):  # noqa: ARG002 - the FakeCard.write_fault signature
        if self.lost:
            return True
        if self.step != self.target:
            return False
        if value != 0.0:
            self.nonzero = True
            return False
        self.lost = self.nonzero
        return self.lost


def _card_factory(card, policy, calls):
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig

    def factory(i):
        calls.append(i)
        policy.step = i
        return DaqBackend(DaqConfig(), clock=card.clock)

    return factory


@pytest.mark.parametrize("target", range(len(RIG_STEPS)), ids=RIG_STEPS)
def test_a_failed_final_write_of_any_rig_step_stops_the_tuning_there(tmp_path, monkeypatch, target):
    pytest.importorskip("nidaqmx")
    from tests.runtime.fake_daqmx import FakeCard, VirtualClock, install

    policy, calls = LostAtFinalZero(target), []
    card = FakeCard(PAPER_MODEL, clock=VirtualClock(), noise_rpm=0.5, seed=5, write_fault=policy)
    install(monkeypatch, card)
    settings = AutotuneSettings(segment_s=3.0, closed_loop_noise_draws=8, max_iterations=3)
    factory = _card_factory(card, policy, calls)
    if target < 2:
        with pytest.raises(RigStepFailed) as info:
            autotune(factory, settings, tmp_path, designer=kuhn_designer, sleep=card.clock.sleep)
        exc = info.value
        steps, driven = exc.steps, exc.output_may_be_v
        assert "final 0 V write failed" in str(exc)
    else:
        result = autotune(factory, settings, tmp_path, designer=kuhn_designer, sleep=card.clock.sleep)
        steps, driven = result.rig_steps, result.output_may_be_v
        last = result.iterations[-1]
        assert last.index == target - 1 and "0 V write failed" in last.outcome and last.outcome != "accepted"
        assert result.final_index != last.index
    # Nothing ran after the failure: no rest, no further experiment on a motor that may be driven.
    assert calls == list(range(target + 1))
    assert [s["step"] for s in steps] == RIG_STEPS[:target + 1]
    assert all(s["safe_stop_ok"] for s in steps[:-1]) and not steps[-1]["safe_stop_ok"]
    # The card really is still driven, at the value reported.
    assert card.ao["Dev1/ao0"] != 0.0 and driven == pytest.approx(card.ao["Dev1/ao0"])
    assert steps[-1]["output_may_be_v"] == driven and steps[-1]["final_write_v"] is None


@pytest.mark.parametrize("target", range(len(RIG_STEPS)), ids=RIG_STEPS)
def test_the_command_exits_1_and_says_the_output_may_still_be_driven(tmp_path, monkeypatch, capsys, target):
    pytest.importorskip("nidaqmx")
    import functools

    import servotune.autotune
    import servotune.commands.autotune as command
    from servotune.runtime.daq_backend import DaqBackend
    from tests.runtime.fake_daqmx import FakeCard, VirtualClock, install

    policy = LostAtFinalZero(target)
    card = FakeCard(PAPER_MODEL, clock=VirtualClock(), noise_rpm=0.5, seed=5, write_fault=policy)
    install(monkeypatch, card)
    steps_seen = []

    def daq_backend(args, ts):
        policy.step = len(steps_seen)
        steps_seen.append(policy.step)
        return DaqBackend(command.daq_backend.__wrapped__(args, ts).config, clock=card.clock)

    daq_backend_real = command.daq_backend
    daq_backend.__wrapped__ = daq_backend_real
    monkeypatch.setattr(command, "daq_backend", daq_backend)
    fast = functools.partial(servotune.autotune.autotune, designer=kuhn_designer, sleep=card.clock.sleep)
    monkeypatch.setattr(servotune.autotune, "autotune", fast)
    out = tmp_path / "out"
    rc = main(["autotune", "--backend", "daq", "--setpoint", "200", "--max-iterations", "3", "-o", str(out)])
    err = capsys.readouterr().err
    driven = card.ao["Dev1/ao0"]
    assert rc == 1 and driven != 0.0, err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "may still be driven" in errors[0] and f"{driven:g} V" in errors[0], err
    assert "servotune zero" in errors[0] and "0 V written" not in err and "output is at 0 V" not in err
    summary = json.loads((out / "autotune.json").read_text())
    assert summary["output_may_be_v"] == pytest.approx(driven)
    assert summary["rig_steps"][-1]["step"] == RIG_STEPS[target] and not summary["rig_steps"][-1]["safe_stop_ok"]
    report = (out / "report.md").read_text()
    assert "may still be driven" in report and f"| {RIG_STEPS[target]} |" in report and "FAILED" in report
    assert "0 V written" not in report


def test_a_second_autotune_into_the_same_folder_is_refused(tmp_path, plant_file, capsys):
    from servotune.outputs import output_folder_lock

    out = tmp_path / "at"
    lock = output_folder_lock(out)  # another autotune (or pipeline) is writing it
    try:
        rc = main(["autotune", "--backend", "sim", "--model", str(plant_file), "--setpoint", "200", "-o", str(out)])
    finally:
        lock.release()
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error:") and "another servotune run is writing" in err, err
    assert not out.exists()


@pytest.mark.slow
# 200 RPM on K+T-L+: a corner where a design at the nominal targets held them only on the box's
# centre and missed them on the true plant (2.65 %), before the designs aimed inside them.
@pytest.mark.parametrize("setpoint, signs", [(50.0, (1, -1, 1)), (800.0, (-1, 1, 1)), (200.0, (1, -1, 1))])
def test_the_command_tunes_the_envelope_pid_at_any_setpoint(tmp_path, setpoint, signs):
    """Issue 19: `servotune autotune` (the envelope and the 2-DOF PID designer by default) at a low and
    a high set-point on a corner plant: a controller is written, and it holds the envelope on the true
    plant (the nominal targets; bench/autotune.py --setpoints runs all 8 corners at 4 set-points)."""
    from servotune.design.envelope import Envelope, check_envelope
    from servotune.kernel.controller_file import controller_from_dict
    from servotune.kernel.pid import PidController

    truth = FopdtModel(PAPER_MODEL.gain * (1 + 0.2 * signs[0]), PAPER_MODEL.time_constant_s * (1 + 0.2 * signs[1]),
                       PAPER_MODEL.dead_time_s * (1 + 0.3 * signs[2]))
    plant = tmp_path / "plant.json"
    write_model_file(plant, truth.to_dict())
    out = tmp_path / "tune"
    assert main(["autotune", "--backend", "sim", "--model", str(plant), "--setpoint", f"{setpoint:g}",
                 "-o", str(out)]) == 0
    data = json.loads((out / "controller.json").read_text())
    ctrl = controller_from_dict(data)
    assert isinstance(ctrl, PidController) and ctrl.anti_windup == "back-calculation"
    check = check_envelope(ctrl, truth, Envelope.from_dict(data["envelope"]))
    assert check.ok, check.worst()
    assert data["autotune"]["predicted"]["envelope"]["ok"]  # what the verification required, on the centre


@pytest.mark.parametrize("flag, expected", [([], None), (["--design", "pid"], None),
                                            (["--design", "pidnn"], "design_pidnn")])
def test_the_design_option_picks_the_designer(tmp_path, plant_file, monkeypatch, flag, expected):
    # Without --design pidnn the library's default designer runs (the 2-DOF PID over the envelope).
    import servotune.autotune

    seen = {}

    def capture(factory, settings, out, **kwargs):
        seen.update(kwargs, envelope=settings.envelope)
        raise KeyboardInterrupt  # stop before any rig step: only the call is under test

    monkeypatch.setattr(servotune.autotune, "autotune", capture)
    rc = main(["autotune", "--backend", "sim", "--model", str(plant_file), "--setpoint", "200",
               "-o", str(tmp_path / "o")] + flag)
    assert rc == 130  # the interrupt, as a user's Ctrl-C between rig steps
    designer = seen.get("designer")
    assert seen["envelope"] is True
    assert (designer is None) if expected is None else (designer.__name__ == expected)
