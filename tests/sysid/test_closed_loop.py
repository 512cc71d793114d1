"""Closed-loop (indirect output-error) identification with a known controller.

The logs are simulated by ``servotune.kernel.simulate.simulate_closed_loop`` (its own loop, independent of
the one in ``servotune.sysid.closed_loop``), and the measured output is rebuilt with the same noise draws
the simulator fed to the controller.
"""

import itertools

import numpy as np
import pytest

from servotune.design.kuhn import kuhn_pid
from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import Scenario, make_scenario
from servotune.kernel.simulate import simulate_closed_loop
from servotune.sysid.closed_loop import fit_closed_loop, simulate_loop
from servotune.sysid.fit import fit_fopdt

SHORT = Scenario("short", 3.0, ((0.0, 200.0), (1.5, 300.0)))


def _controllers(model: FopdtModel) -> dict:
    g = kuhn_pid(model)
    return {"pid": PidController(g.kp, g.ki, g.kd),
            "pidnn": PidnnController.from_pid(g.kp, g.ki, g.kd)}


def _log(controller, truth, scenario, noise_rpm=0.0, seed=0):
    res = simulate_closed_loop(controller, truth, scenario, noise_rpm=noise_rpm, seed=seed)
    noise = (noise_rpm / RPM_PER_VOLT) * np.random.default_rng(seed).standard_normal(res.t_s.size)
    return res.t_s, res.r_v, res.u_v, res.y_v + (noise if noise_rpm > 0 else 0.0)


def _theta(m: FopdtModel) -> np.ndarray:
    return np.array([m.gain, m.time_constant_s, m.dead_time_s])


def _random_plants(n, seed):
    rng = np.random.default_rng(seed)
    return [FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))
            for _ in range(n)]


CORNERS = [FopdtModel(PAPER_MODEL.gain * a, PAPER_MODEL.time_constant_s * b, PAPER_MODEL.dead_time_s * c)
           for a, b, c in itertools.product((0.8, 1.2), (0.8, 1.2), (0.7, 1.3))]


@pytest.mark.parametrize("kind", ["pid", "pidnn"])
def test_simulated_loop_is_the_design_simulators_loop(kind):
    # sysid's loop is the simulator's (servotune.kernel.simulate.run_single_loop); both equal the
    # step contract written out here with the plant's own step.
    from servotune.kernel.plant import discretise, initial_state, step

    truth = _random_plants(1, 3)[0]
    ctrl = _controllers(PAPER_MODEL)[kind]
    res = simulate_closed_loop(ctrl, truth, SHORT)
    y, u = simulate_loop(ctrl, truth, res.r_v)
    p, cs = discretise(truth, ctrl.sample_time_s), ctrl.initial_state()
    ps = initial_state(p)
    y_ref, u_ref = [], []
    for r in res.r_v:
        y_ref.append(ps.y)
        u_k, cs = ctrl.step(cs, float(r), ps.y)
        u_k = min(max(u_k, ctrl.u_min_v), ctrl.u_max_v)
        u_ref.append(u_k)
        ps = step(p, ps, u_k)
    for y_sim, u_sim in ((y, u), (res.y_v, res.u_v)):
        np.testing.assert_allclose(y_sim, y_ref, atol=1e-12)
        np.testing.assert_allclose(u_sim, u_ref, atol=1e-12)


@pytest.mark.parametrize("kind", ["pid", "pidnn"])
@pytest.mark.parametrize("i", range(2))
def test_noise_free_log_recovers_random_plant(kind, i):
    truth = _random_plants(2, 11 if kind == "pid" else 12)[i]
    # The controller is designed for another plant (the paper's): identification must not rely
    # on a loop that is tuned to the truth.
    ctrl = _controllers(PAPER_MODEL)[kind]
    t, r, u, y = _log(ctrl, truth, SHORT)
    fit = fit_closed_loop(t, r, y, ctrl, u_v=u, noise_draws=4)
    np.testing.assert_allclose(_theta(fit.model), _theta(truth), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("kind", ["pid", "pidnn"])
def test_noisy_log_recovers_random_plant_within_intervals(kind):
    truth = _random_plants(1, 21 if kind == "pid" else 22)[0]
    ctrl = _controllers(truth)[kind]
    t, r, u, y = _log(ctrl, truth, SHORT, noise_rpm=2.0, seed=5)
    fit = fit_closed_loop(t, r, y, ctrl, u_v=u, noise_draws=16)
    z = (_theta(fit.model) - _theta(truth)) / np.array([fit.std[k] for k in ("K", "T", "L")])
    assert np.all(np.abs(z) < 4.0), z
    # ... and the intervals are informative: within 5 % (K, T) and a sample (L) of the truth.
    assert np.all(np.abs(_theta(fit.model) - _theta(truth)) < [0.05 * truth.gain, 0.05 * truth.time_constant_s, 0.01])


@pytest.mark.slow
def test_direct_fit_is_biased_in_closed_loop_indirect_is_not():
    # The controller feeds the measurement noise back into u, so the direct output-error fit on
    # (u, y) explains some of the noise by the plant: its T comes out low in every seed, by about
    # one of its own standard deviations at 20 RPM of noise (the bias grows with the noise
    # power). The indirect fit's errors are centred on the truth.
    g = kuhn_pid(PAPER_MODEL, fast=True)
    ctrl = PidController(g.kp, g.ki, g.kd)
    z_direct, z_indirect = [], []
    for seed in range(4):
        t, r, u, y = _log(ctrl, PAPER_MODEL, make_scenario("profile"), noise_rpm=20.0, seed=seed)
        direct = fit_fopdt(t, u, y, initial_state="free")
        indirect = fit_closed_loop(t, r, y, ctrl, u_v=u, noise_draws=16)
        z_direct.append((direct.time_constant_s - PAPER_MODEL.time_constant_s) / direct.std["T"])
        z_indirect.append((indirect.model.time_constant_s - PAPER_MODEL.time_constant_s) / indirect.std["T"])
    assert max(z_direct) < 0.0 and np.mean(z_direct) < -0.5, z_direct
    # Four draws of a centred, unit-variance z: their mean is within ±1.5 (3 sd) but for 0.3 %.
    assert abs(np.mean(z_indirect)) < 1.5 and max(abs(z) for z in z_indirect) < 3.0, z_indirect


def _coverage(n_runs: int, noise_draws: int) -> np.ndarray:
    """Share of runs whose 95 % interval holds the truth, per K, T, L; PIDNN on the corners."""
    ctrl = _controllers(PAPER_MODEL)["pidnn"]
    sc = make_scenario("profile")
    noise_rng = np.random.default_rng(2026)
    hits = np.zeros(3)
    for i in range(n_runs):
        truth = CORNERS[i % len(CORNERS)]
        t, r, u, y = _log(ctrl, truth, sc, noise_rpm=float(noise_rng.uniform(1.0, 3.0)), seed=1000 + i)
        fit = fit_closed_loop(t, r, y, ctrl, u_v=u, noise_draws=noise_draws, seed=i)
        ci = fit.ci95
        hits += [ci[k][0] <= v <= ci[k][1] for k, v in zip(("K", "T", "L"), _theta(truth))]
    return hits / n_runs


@pytest.mark.slow
def test_intervals_cover_the_truth_on_the_corner_plants_quick():
    # 8 runs, 24 intervals: at 95 % coverage, 20 or fewer hits has probability < 3 %.
    share = _coverage(8, 32)
    assert share.sum() * 8 >= 21, share


@pytest.mark.slow
def test_intervals_cover_the_truth_in_90_percent_of_50_runs():
    share = _coverage(50, 64)
    print("coverage K, T, L:", share)
    assert np.all(share >= 0.9), share


@pytest.mark.parametrize("case, message", [
    ("length", "one length"),
    ("jitter", "grid of Ts"),
    ("rest", "stays at 0"),
    ("nan", "finite"),
    ("nostart", "start model"),
])
def test_bad_input_is_a_value_error(case, message):
    ctrl = _controllers(PAPER_MODEL)["pid"]
    t, r, u, y = _log(ctrl, PAPER_MODEL, SHORT)
    kwargs = {"u_v": u}
    if case == "length":
        y = y[:-1]
    elif case == "jitter":
        t = t.copy()
        t[5] += 0.003
    elif case == "rest":
        r = np.zeros_like(r)
    elif case == "nan":
        y = y.copy()
        y[3] = np.nan
    elif case == "nostart":
        kwargs = {}
    with pytest.raises(ValueError, match=message):
        fit_closed_loop(t, r, y, ctrl, **kwargs)


def test_the_held_loop_without_a_missed_instant_is_the_uniform_loop():
    from servotune.sysid.closed_loop import _held_loop, _loop

    ctrl = _controllers(PAPER_MODEL)["pidnn"]
    r = SHORT.reference_v(0.01)
    noise = 0.01 * np.random.default_rng(3).standard_normal(r.size)
    for v in (None, noise):
        y_u, u_u = _loop(ctrl, PAPER_MODEL, r, v)
        y_h, u_h = _held_loop(ctrl, PAPER_MODEL, r, v, np.arange(r.size))
        np.testing.assert_allclose(y_h, y_u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(u_h, u_u, rtol=0, atol=1e-12)


def _run_with_stalls(truth, stalls, noise_rpm, seed):
    """A software-paced runtime run on virtual time whose process stalls inside some writes: its log
    skips the instants the stalls covered, as a loaded PC's does."""
    from servotune.runtime.backends import SimBackend
    from servotune.runtime.loop import LoopSettings, run
    from servotune.runtime.safety import SafetyLimits
    from tests.runtime.fake_daqmx import VirtualClock

    clock = VirtualClock()

    class Stalling(SimBackend):
        def write_u(self, u_v):
            super().write_u(u_v)
            clock.sleep(stalls.get(len(self.writes), 0.0))

    ctrl = _controllers(PAPER_MODEL)["pidnn"]
    backend = Stalling(truth, 0.01, noise_rpm=noise_rpm, seed=seed)
    result = run(ctrl, backend, make_scenario("profile").reference_v(0.01), LoopSettings(0.01, realtime=True),
                 SafetyLimits(max_consecutive_late=None), clock=clock)
    rows = result.control_rows()
    return ctrl, result, (result.t_s[rows], result.r_v[rows], result.y_v[rows], result.u_v[rows])


def test_a_log_with_missed_samples_is_fitted_on_its_instants_and_holds():
    """Issue 21: plain machine load gives 0-4 missed samples per 15 s run; the fit refused such a log
    ("must be sampled uniformly") and the autotune fell back to the raw log. The held loop fits it."""
    truth = FopdtModel(PAPER_MODEL.gain * 1.1, PAPER_MODEL.time_constant_s * 0.9, PAPER_MODEL.dead_time_s * 1.2)
    stalls = {120: 0.035, 505: 0.052, 512: 0.021, 1010: 0.08}  # in the step responses, where it matters
    ctrl, result, (t, r, y, u) = _run_with_stalls(truth, stalls, noise_rpm=1.0, seed=4)
    assert result.ended == "completed" and result.missed_samples >= 10  # the log really skips instants
    fit = fit_closed_loop(t, r, y, ctrl, u_v=u, start=PAPER_MODEL, noise_draws=16)
    for est, true, tol in zip(_theta(fit.model), _theta(truth), (0.01, 0.03, 0.1)):
        assert est == pytest.approx(true, rel=tol)
    ci = fit.ci95
    assert all(lo <= v <= hi for (lo, hi), v in zip(ci.values(), _theta(truth)))
    # The residual is the noise: the holds are modelled (a uniform-grid fit of the same rows would
    # see a plant that jumps where the log skips).
    assert np.std(fit.residual_v) * RPM_PER_VOLT < 1.5
    # From the direct fit (no start model) too: the record is made uniform by holding u.
    assert fit_closed_loop(t, r, y, ctrl, u_v=u, noise_draws=4).model.gain == pytest.approx(truth.gain, rel=0.01)
