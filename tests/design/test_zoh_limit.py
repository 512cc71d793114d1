"""servotune.design.zoh_limit: never earlier than the continuous limit, and its inputs really settle there."""

import numpy as np
import pytest

from servotune.design.bounds import sampled_bound_s, setpoint_step_bound_s
from servotune.design.zoh_limit import ratio_target_samples, zoh_settling_limit
from servotune.kernel import plant as sysid_plant
from servotune.kernel.model import FopdtModel
from tests.conftest import STANDARD_PLANTS

TS = 0.01
EVENTS = [(0.0, 1.0), (1.0, 2.0), (2.0, 1.0)]


@pytest.mark.parametrize("name", list(STANDARD_PLANTS))
@pytest.mark.parametrize("event", EVENTS)
def test_never_earlier_than_the_continuous_limit_and_the_inputs_settle_there(name, event):
    model = STANDARD_PLANTS[name]
    r0, r1 = event
    band = 0.02 * abs(r1 - r0)
    lim = zoh_settling_limit(model, r0, r1, band, TS)
    bound = sampled_bound_s(setpoint_step_bound_s(model, r0, r1, band, -10.0, 10.0), TS)
    assert lim.time_s >= bound - 1e-12
    # The returned inputs, then the hold input, simulated on the exact plant: inside the band
    # from sample k on (long after the LP's horizon), and not at sample k − 1.
    u = np.concatenate([lim.inputs_v, np.full(3000, r1 / model.gain)])
    assert np.all(np.asarray(lim.inputs_v) >= -10.0 - 1e-9) and np.all(np.asarray(lim.inputs_v) <= 10.0 + 1e-9)
    y = sysid_plant.simulate(sysid_plant.discretise(model, TS), u, r0 / model.gain, model.gain)
    assert np.all(np.abs(y[lim.samples:] - r1) <= band * (1 + 1e-9))
    assert abs(y[lim.samples - 1] - r1) > band * (1 - 1e-9) or lim.samples == 0


def test_paper_model_limits_equal_the_sampled_continuous_ones():
    # For the paper's model the held input loses nothing: 9, 9 and 8 samples (0.09, 0.09, 0.08 s).
    model = STANDARD_PLANTS["paper"]
    got = [zoh_settling_limit(model, r0, r1, 0.02 * abs(r1 - r0), TS).samples for r0, r1 in EVENTS]
    assert got == [9, 9, 8]


def test_a_short_limit_leaves_no_slack_under_the_ratio_target():
    model = STANDARD_PLANTS["fast-lag"]
    lim = zoh_settling_limit(model, 2.0, 1.0, 0.02, TS)
    assert lim.samples == 3 and ratio_target_samples(lim.samples, 1.3) == 3


def test_an_unholdable_set_point_is_an_error():
    with pytest.raises(ValueError):
        zoh_settling_limit(STANDARD_PLANTS["paper"], 0.0, 20.0, 0.4, TS)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_limit_is_the_earliest_sample_any_held_input_settles_at(seed):
    """On seeded random plants and steps: the returned k settles and k − 1 does not (the search
    starts at the continuous bound; settling is monotone in k, so this is the earliest)."""
    from servotune.design.zoh_limit import _inputs_settling_at

    rng = np.random.default_rng(seed)
    m = FopdtModel(rng.uniform(0.5, 1.5), rng.uniform(0.1, 1.0), rng.uniform(0.0, 0.08))
    top = 9.0 * m.gain
    for a, b in [tuple(rng.uniform(0.0, top, 2)), (0.5 * top, 0.5 * top + 0.05), (top, 0.1 * top)]:
        band = 0.02 * abs(b - a)
        k = zoh_settling_limit(m, a, b, band, 0.01).samples
        assert _inputs_settling_at(m, a, b, band, 0.01, -10.0, 10.0, k, 20) is not None
        assert k == 1 or _inputs_settling_at(m, a, b, band, 0.01, -10.0, 10.0, k - 1, 20) is None
