"""Ripple as a periodic component (servotune.sysid.ripple): found when there, not when not."""

import dataclasses

import numpy as np
import pytest

from servotune.kernel.motor import DEFAULT_MOTOR, MotorPlant, random_motor
from servotune.kernel.simulate import simulate_open_loop
from servotune.runtime.experiment import StaircaseExperiment
from servotune.sysid.identify import identify
from servotune.sysid.ripple import (
    apparent_frequency_hz,
    estimate_ripple,
    record_ripple,
    remove_ripple,
    ripple_filter_s,
)

TS = 0.01


@pytest.mark.parametrize("freq_hz, amp_v", [(7.3, 0.01), (31.0, 0.004), (46.2, 0.02)])
def test_a_sinusoid_in_white_noise_is_estimated_and_removed(freq_hz, amp_v):
    rng = np.random.default_rng(5)
    k = np.arange(300)
    y = 1.5 + amp_v * np.sin(2 * np.pi * freq_hz * TS * k + 0.7) + 0.0025 * rng.standard_normal(k.size)
    est = estimate_ripple(y, TS)
    assert est.significant
    assert est.frequency_hz == pytest.approx(freq_hz, abs=0.05)
    assert est.amplitude_v == pytest.approx(amp_v, rel=0.1)
    assert est.noise_std_v == pytest.approx(0.0025, rel=0.1)
    assert est.raw_std_v > est.noise_std_v
    cleaned, _ = remove_ripple(y, TS)
    assert np.std(cleaned - 1.5) == pytest.approx(0.0025, rel=0.1)


def test_white_noise_alone_is_rarely_called_ripple():
    rng = np.random.default_rng(0)
    found = sum(estimate_ripple(0.0025 * rng.standard_normal(200), TS).significant for _ in range(300))
    assert found <= 3  # SIGNIFICANCE = 1e-3: under 1 % of 300 windows, even with the test's first-term bound


@pytest.mark.parametrize("seed", [2, 4, 6, 8], ids=lambda s: f"random{s}")
def test_a_staircase_gives_the_true_noise_and_the_pulses_per_revolution(seed):
    motor = random_motor(seed)  # these seeds carry ripple the tacho filter does not hide
    u = StaircaseExperiment().input_v()
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=0.5, seed=seed)
    report = record_ripple(np.arange(u.size) * TS, u, y)
    assert report.noise_std_rpm == pytest.approx(0.5, rel=0.06)
    assert report.raw_std_v * 200 > 1.3 * 0.5  # read as white noise, the ripple would inflate σ
    assert report.pulses_per_rev == motor.ripple_pulses_per_rev


def test_without_ripple_the_noise_is_the_noise():
    motor = dataclasses.replace(DEFAULT_MOTOR, ripple_fraction=0.0)
    u = StaircaseExperiment().input_v()
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=1.0, seed=3)
    report = record_ripple(np.arange(u.size) * TS, u, y)
    assert report.noise_std_rpm == pytest.approx(1.0, rel=0.06)
    assert report.ripple_fraction is None or sum(r["significant"] for r in report.levels) <= 1


def test_identify_reports_the_noise_with_the_ripple_removed():
    t = np.arange(600) * TS
    u = np.where(t >= 1.0, 2.0, 1.0)
    _, y = simulate_open_loop(MotorPlant(dataclasses.replace(DEFAULT_MOTOR, tacho_filter_s=0.0), TS), u,
                              noise_rpm=0.5, seed=1)
    result = identify(t, u, y)
    noise = result.extra["noise"]
    assert noise["noise_std_rpm"] == pytest.approx(0.5, rel=0.15)
    assert result.residuals["std_v"] * 200 > 2 * noise["noise_std_rpm"]


def test_the_apparent_frequency_folds_into_the_nyquist_band():
    assert apparent_frequency_hz(200.0, 12, TS) == pytest.approx(40.0)  # 40 Hz, below 50
    assert apparent_frequency_hz(400.0, 12, TS) == pytest.approx(20.0)  # 80 Hz folds to 20
    assert apparent_frequency_hz(-500.0, 12, TS) == pytest.approx(0.0)  # 100 Hz: on a multiple of fs


def test_a_closed_loop_residual_loses_its_ripple_and_keeps_an_excursion():
    from servotune.sysid.ripple import without_ripple

    rng = np.random.default_rng(9)
    n = 1500
    r = np.repeat([1.0, 2.0, 1.0], n // 3)
    k = np.arange(n)
    white = 0.0025 * rng.standard_normal(n)
    freq = np.where(r > 1.5, 23.0, 41.0)  # the apparent frequency follows the speed
    ripple = 0.008 * np.sin(2 * np.pi * freq * TS * k)
    cleaned = without_ripple(r, white + ripple, TS)
    settled = np.concatenate([np.arange(s + 250, s + 500) for s in (0, 500, 1000)])
    assert np.std(cleaned[settled]) == pytest.approx(0.0025, rel=0.15)
    np.testing.assert_array_equal(without_ripple(r, white, TS), white)  # no ripple: unchanged
    bump = white + np.where((k >= 800) & (k < 810), 0.05, 0.0)
    np.testing.assert_array_equal(without_ripple(r, bump, TS), bump)  # an excursion is no ripple


def test_the_structure_factor_is_one_for_white_noise_and_grows_with_a_slow_misfit():
    from servotune.sysid.ripple import structure_factor

    rng = np.random.default_rng(4)
    n = 1500
    r = np.repeat([1.0, 2.0, 1.0], n // 3)
    white = 0.0025 * rng.standard_normal(n)
    assert structure_factor(r, white, TS) == pytest.approx(1.0, abs=0.1)
    t = np.arange(n) * TS
    misfit = 0.015 * np.exp(-((t - 5.5) / 0.8) ** 2)  # a slow bump the model misses, 15 mV
    assert structure_factor(r, white + misfit, TS) > 1.2


@pytest.mark.parametrize("seed", [2, 4, 10, 12])
def test_the_tacho_filter_is_read_from_the_ripples_fall_with_speed(seed):
    # Two held levels, as the autotune's step experiment holds them: the ripple's fraction falls
    # with speed as the tacho filter's gain at p·ω, which gives τ and the fraction before it.
    motor = random_motor(seed)
    t = np.arange(1700) * TS
    u = np.where((t // 3.4) % 2 == 0, 1.14, 2.28)
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=0.5, seed=seed)
    report = record_ripple(t, u, y)
    assert report.pulses_per_rev == motor.ripple_pulses_per_rev
    tau, fraction = ripple_filter_s(report, report.pulses_per_rev)
    assert tau == pytest.approx(motor.tacho_filter_s, abs=1e-3)
    assert fraction == pytest.approx(motor.ripple_fraction, rel=0.15)


def test_without_two_speeds_the_filter_is_not_guessed():
    motor = random_motor(2)
    t = np.arange(700) * TS
    u = np.full(t.size, 1.5)
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=0.5, seed=1)
    tau, fraction = ripple_filter_s(record_ripple(t, u, y), motor.ripple_pulses_per_rev)
    assert tau == 0.0 and fraction > 0.0
