"""The learning bound's parts (servotune.design.learning_bound): profile, IAE, LP floor, the NLP's loop."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.design.kuhn import kuhn_pid
from servotune.design.learning_bound import (
    FREE,
    REP_S,
    LearningBoundNlp,
    at_faces,
    corner_plants,
    exact_iae,
    iae_floor,
    repeated_profile,
)
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import discretise


@pytest.fixture(scope="module")
def kuhn_network():
    g = kuhn_pid(PAPER_MODEL)
    return PidnnController.from_pid(g.kp, g.ki, g.kd, 0.01)


def test_the_profile_repeats_200_400_200_rpm():
    sc = repeated_profile(2)
    assert sc.duration_s == 2 * REP_S
    assert sc.setpoints_rpm == ((0.0, 200.0), (5.0, 400.0), (10.0, 200.0), (20.0, 400.0), (25.0, 200.0))


def test_the_corners_are_the_eight_signs_around_the_paper_model():
    corners = corner_plants()
    assert len({name for name, _ in corners}) == 8
    gains = sorted({round(m.gain / PAPER_MODEL.gain, 6) for _, m in corners})
    delays = sorted({round(m.dead_time_s / PAPER_MODEL.dead_time_s, 6) for _, m in corners})
    assert gains == [0.8, 1.2] and delays == [0.7, 1.3]


def test_no_controller_beats_the_lp_floor(kuhn_network):
    # The floor covers 1.5 s after each of the repetition's two steps; the repetition's IAE
    # includes those 1.5 s windows and more, so any controller's IAE is above the floor.
    floor = iae_floor(PAPER_MODEL, 1.0, 2.0) + iae_floor(PAPER_MODEL, 2.0, 1.0)
    iae = exact_iae(kuhn_network, kuhn_network.weights, PAPER_MODEL)
    assert 0.0 < floor < iae
    # The floor of a step is at least what the dead time alone costs: L·|Δr|, y cannot move before L.
    assert iae_floor(PAPER_MODEL, 1.0, 2.0) >= PAPER_MODEL.dead_time_s * 1.0 - 1e-9


def test_at_faces_names_the_weights_on_the_box(kuhn_network):
    w0 = kuhn_network.weights
    lo, hi = w0 - 1.0, w0 + 1.0
    assert at_faces(w0, w0, lo, hi) == "interior"
    w = w0.copy()
    w[FREE[-1]] = hi[FREE[-1]]
    assert at_faces(w, w0, lo, hi) == "w_D hi"


@pytest.mark.slow
def test_the_nlp_loop_is_the_simulated_loop_over_one_repetition(kuhn_network):
    # The NLP simulates the first step and one repetition; the exact IAE simulates 5 repetitions
    # on the hard-saturation loop. Periodic once the first step has settled: they agree.
    plant = PAPER_MODEL
    nlp = LearningBoundNlp.build(discretise(plant, 0.01).delay_samples, kuhn_network)
    own = nlp.nlp_iae(kuhn_network.weights, plant)
    exact = exact_iae(kuhn_network, kuhn_network.weights, plant)
    assert own == pytest.approx(exact, rel=1e-4)
    with pytest.raises(ValueError, match="whole samples of delay"):
        nlp.nlp_iae(kuhn_network.weights, corner_plants()[1][1])
    assert np.isfinite(own)
