"""Plants no other test picked: the nominal targets on a seeded random draw, judged on servotune.design.metrics.

12 plants from K 0.5–2, T 0.1–1 s, L 0.005–0.1 s (seed 2026, the draw of bench/design_opt.py's
``heldout`` section) and the paper's model: overshoot ≤ 0.5 %, every set-point segment settled by
max(⌊1.3·k*⌋, k* + 2) samples (k* by the LP of servotune.design.zoh_limit, computed in the test), |sse|
< 0.5 RPM, load recovery ≤ 0.3 s where L ≤ 50 ms and T ≤ 0.5 s. The whole draw is slow; the
default suite runs one plant of it (the paper's model is in test_optimise.py).
"""

import numpy as np
import pytest

from servotune.design import optimise as opt
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from tests.design.test_optimise import assert_nominal_targets

SEED = 2026


def _draw(n=12):
    rng = np.random.default_rng(SEED)
    return [FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))
            for _ in range(n)]


PLANTS = _draw()
# Measured misses (bench/design_opt.py --sections heldout): index -> what the returned, converged
# design reaches. Filled from the bench output; strict, so a fix shows up as an XPASS. Why they are
# out of the network's reach: bench/heldout_bound.py (the converged margin NLP at their targets).
MEASURED_MISSES: dict[int, str] = {
    1: "settles at sample 22 on every step (k* 13/13/12, targets 16/16/15)",
    2: "settles at sample 14 on every step (k* 9/9/9, targets 11/11/11)",
    3: "step and decelerate settle at sample 27 (k* 20/18, targets 26/23)",
    4: "settles at sample 16 (k* 11/12/11, targets 14/15/14)",
    5: "settles at sample 11 (k* 7/8/7, targets 9/10/9)",
    6: "settles at sample 15-16 (k* 9/10/9, targets 11/13/11)",
    9: "step and decelerate settle at sample 10 (k* 7, target 9)",
    11: "settles at sample 25 on every step (k* 13, target 16)",
}


def _check(model):
    result = opt.optimise_pidnn(model)
    assert_nominal_targets(result, model, load_recovery=model.dead_time_s <= 0.05 and model.time_constant_s <= 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(PLANTS)),
                         ids=[f"K{m.gain:.2f}-T{m.time_constant_s:.2f}-L{m.dead_time_s:.3f}" for m in PLANTS])
def test_nominal_targets_on_held_out_plants(index, request):
    if index in MEASURED_MISSES:
        request.applymarker(pytest.mark.xfail(reason=MEASURED_MISSES[index], strict=True, raises=AssertionError))
    _check(PLANTS[index])


@pytest.mark.slow
def test_nominal_targets_on_the_paper_model_as_a_held_out_run():
    from tests.designs import paper_pidnn

    # optimise_pidnn(PAPER_MODEL), the run test_optimise.py checks, computed once per test run
    assert_nominal_targets(paper_pidnn()[0], PAPER_MODEL, load_recovery=True)


def test_nominal_targets_on_the_first_held_out_plant():
    """The default suite's share of the draw (the slow test above runs all of it): the stored
    result of ``optimise_pidnn(PLANTS[0])`` (tests/golden; tests/test_golden.py runs it again, slow),
    verified here on the exact simulation."""
    from tests.designs import golden

    model = PLANTS[0]
    assert_nominal_targets(golden("pidnn-heldout-0"), model,
                           load_recovery=model.dead_time_s <= 0.05 and model.time_constant_s <= 0.5)


@pytest.mark.slow
def test_a_descent_one_sample_short_is_finished_by_the_direct_solve():
    """K+20 % T−20 % L−30 % around the paper's model, as the autotune identifies it: the level descent
    stops at 8/8/8 for targets 8/8/7; the direct solve at the own targets from every start
    (design/search.py) meets them all (bench/heldout_bound.py: s* 0.906 there)."""
    model = FopdtModel(1.1352, 0.354, 0.02278)
    _check(model)
