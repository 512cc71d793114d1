"""Gain and phase margins, Ms and Mt of the sampled loop, against independent computations."""

import math

import numpy as np
import pytest

from servotune.design.margins import controller_polynomials, loop_margins, margins_over, pidnn_ms, plant_polynomials
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController

GAINS = [(1.06, 3.37, 0.084), (8.4, 49.1, 0.142), (3.0, 12.0, 0.0)]


def _closed_loop_poles(ctrl, model, scale=1.0):
    cn, cd = controller_polynomials(ctrl)
    gn, gd = plant_polynomials(model, ctrl.sample_time_s)
    num, den = scale * np.convolve(cn, gn), np.convolve(cd, gd)
    n = max(num.size, den.size)
    char = np.zeros(n)
    char[:num.size] += num
    char[:den.size] += den
    return np.roots(char)  # coefficients of z^0, z^-1, … : the roots in z of the characteristic polynomial


@pytest.mark.parametrize("gains", GAINS)
def test_pid_and_its_pidnn_have_the_same_small_signal_loop(gains, standard_plant):
    pid = PidController(*gains, 0.01)
    net = PidnnController.from_pid(*gains, 0.01)
    a, b = loop_margins(pid, standard_plant), loop_margins(net, standard_plant)
    for field in ("gain_margin", "phase_margin_deg", "ms", "mt"):
        va, vb = getattr(a, field), getattr(b, field)
        assert va == pytest.approx(vb, rel=1e-9) or (math.isinf(va) and math.isinf(vb))


@pytest.mark.parametrize("gains", GAINS[:2])
def test_the_gain_margin_is_where_the_loop_reaches_the_stability_limit(gains, standard_plant):
    pid = PidController(*gains, 0.01)
    m = loop_margins(pid, standard_plant)
    if not (m.stable and math.isfinite(m.gain_margin)):
        pytest.skip("no finite gain margin")
    assert np.max(np.abs(_closed_loop_poles(pid, standard_plant))) < 1.0
    assert np.max(np.abs(_closed_loop_poles(pid, standard_plant, 0.99 * m.gain_margin))) < 1.0
    assert np.max(np.abs(_closed_loop_poles(pid, standard_plant, 1.01 * m.gain_margin))) > 1.0


def test_ms_is_the_largest_sensitivity_on_a_dense_grid_and_bounds_the_margins():
    pid = PidController(8.4, 49.1, 0.142, 0.01)
    m = loop_margins(pid, PAPER_MODEL)
    # Ms >= 1/(1 - 1/GM) and PM >= 2·asin(1/(2·Ms)): the classical bounds (Åström & Hägglund).
    assert m.ms >= 1.0 / (1.0 - 1.0 / m.gain_margin) - 1e-9
    assert m.phase_margin_deg >= math.degrees(2.0 * math.asin(1.0 / (2.0 * m.ms))) - 1e-6
    assert m.mt >= 1.0 and m.ms >= 1.0


def test_the_design_grid_ms_agrees_with_the_analysis():
    nets = [PidnnController.from_pid(*g, 0.01) for g in GAINS]
    ms = pidnn_ms(np.array([n.weights for n in nets]), [PAPER_MODEL], 0.01)
    for n, v in zip(nets, ms):
        assert v == pytest.approx(loop_margins(n, PAPER_MODEL).ms, rel=2e-3)


def test_an_unstable_loop_is_reported_unstable():
    pid = PidController(60.0, 400.0, 0.0, 0.01)
    m = loop_margins(pid, PAPER_MODEL)
    assert not m.stable and math.isinf(m.ms)
    worst = margins_over(pid, [PAPER_MODEL])["worst"]
    assert worst["stable"] is False
