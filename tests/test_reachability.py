"""The reachability bounds behind the strict xfails (servotune.design.reachability), on small budgets.

What the bench (``bench/heldout_bound.py``, 8 starts of 40 000 candidates) measured: held-out plant
#0 (K 0.77, T 0.68 s, L 49 ms) is met by the design, and its margin NLP reaches s* 0.76; plant #1
(K 1.06, T 0.42 s, L 80 ms) is one of the measured misses, s* 6.63 over every converged start. The
minimum over fewer starts can only be larger, so one start must still find s* > 1 there.
"""

from __future__ import annotations

import numpy as np
import pytest

from servotune.design.reachability import (
    MarginBound,
    affine_outputs,
    heldout_plants,
    margin_bound,
    setpoint_only,
)
from servotune.design.zoh_limit import zoh_settling_limit
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.plant import discretise, simulate
from tests.design.test_heldout import MEASURED_MISSES, PLANTS


def test_the_heldout_draw_is_the_tests_draw():
    assert heldout_plants() == PLANTS
    assert 1 in MEASURED_MISSES and 0 not in MEASURED_MISSES


@pytest.mark.slow
def test_a_met_plant_is_reachable_from_one_start():
    bound = margin_bound(PLANTS[0], starts=1, candidates=500)
    assert bound.converged_interior == 1
    assert bound.min_s < 1.0 and bound.exact_margin <= 1.0 and bound.reachable
    assert not bound.out_of_reach


def test_a_measured_miss_stays_out_of_reach_from_one_start():
    bound = margin_bound(PLANTS[1], starts=1, candidates=500)
    assert bound.min_s > 1.0 and bound.exact_margin > 1.0 and not bound.reachable
    assert bound.binding  # the windows that bind are named
    assert bound.to_dict()["min_s"] == bound.min_s


def test_setpoint_only_drops_the_load_window():
    from servotune.design.problem import build_problem
    from servotune.kernel.scenarios import DEFAULT_LOAD_V

    problem = build_problem([PAPER_MODEL], 0, 0.01, (10.0, 10.0, -10.0, 10.0), DEFAULT_LOAD_V, False)
    names = [w.event.name for w in problem.windows]
    kept = setpoint_only(problem)
    assert "load" in names and [w.event.name for w in kept.windows] == [n for n in names if n != "load"]
    assert len(kept.limit_k) == len(kept.windows)


def test_affine_outputs_match_a_simulation_of_the_plant():
    rng = np.random.default_rng(3)
    u = rng.uniform(-10, 10, 40)
    a_mat, c = affine_outputs(PAPER_MODEL, 0.01, 0.5, len(u))
    plant = discretise(PAPER_MODEL, 0.01)
    # The plant's own recursion, from rest at 0.5 V (input 0.5/K), then the inputs u (the last
    # input of the run reaches no output of the n + 1 compared).
    y = simulate(plant, np.concatenate([u, [0.0]]), u0_v=0.5 / PAPER_MODEL.gain, gain=PAPER_MODEL.gain)
    np.testing.assert_allclose(a_mat @ u + c, y[: len(u) + 1], rtol=0, atol=1e-9)
    # The held-input limit is a linear program over this map: k* 9 for the 200 RPM step (README).
    assert zoh_settling_limit(PAPER_MODEL, 0.0, 1.0, 0.02, 0.01).samples == 9


def test_bad_budgets_are_refused():
    with pytest.raises(ValueError, match="starts"):
        margin_bound(PAPER_MODEL, starts=0)
    with pytest.raises(ValueError, match="converged"):
        MarginBound(PAPER_MODEL, (), (), True, 1, 2, 1.0, 1.0, (), (), 0.0)
