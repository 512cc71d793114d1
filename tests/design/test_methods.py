"""Design by method name (servotune.design.methods): every registered method against the rule it names."""

import numpy as np
import pytest

from servotune.design import kuhn, rules
from servotune.design.methods import (
    METHODS,
    DesignLoop,
    ImcOptions,
    KuhnOptions,
    NoOptions,
    PidnnOptOptions,
    RuleOptions,
    SimcOptions,
    design_controller_file,
)
from servotune.design.metrics import response_metrics
from servotune.design.search import SearchSettings
from servotune.kernel.controller_file import controller_from_dict
from servotune.kernel.errors import InputError
from servotune.kernel.kinds import kind_of
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import simulate_closed_loop

RNG = np.random.default_rng(2026)
MODELS = [PAPER_MODEL] + [FopdtModel(RNG.uniform(0.3, 3.0), RNG.uniform(0.1, 2.0), RNG.uniform(0.01, 0.2))
                          for _ in range(3)]
IDS = ["paper", "r1", "r2", "r3"]
LOOP = DesignLoop(0.01, -10.0, 10.0)
FAST = PidnnOptOptions(settings=SearchSettings(stages=("presearch",), candidates=200))


def _parallel_gains(data):
    ctrl = controller_from_dict(data)
    return ctrl.kp, ctrl.ki_per_s, ctrl.kd_s


def test_registry_describes_every_method():
    assert set(METHODS) == {"kuhn", "kuhn-fast", "kuhn-pi", "simc", "amigo", "zn", "cohen-coon", "imc",
                            "pidnn", "pidnn-opt", "pid-opt", "pid-path"}
    for name, spec in METHODS.items():
        assert spec.name == name and spec.reference and spec.structures
        assert spec.kind == ("pidnn" if "PIDNN" in spec.structures else "pid-path" if name == "pid-path" else "pid")
        spec.options_type()  # every option has a default


@pytest.mark.parametrize("model", MODELS[:2], ids=IDS[:2])
def test_pid_methods_give_the_published_rule(model):
    expected = {"kuhn": kuhn.kuhn_pid(model), "kuhn-fast": kuhn.kuhn_pid(model, fast=True),
                "kuhn-pi": kuhn.kuhn_pi(model)}
    for method in rules.RULE_VARIANTS:
        expected[method] = rules.tune(model, method, "pid")[0]
    for method, g in expected.items():
        data = design_controller_file(model, method, LOOP)
        assert controller_from_dict(data) == g.controller(0.01, -10.0, 10.0), method
        assert data["kind"] == "pid" and data["form"] == "parallel" and data["method"] == method


@pytest.mark.parametrize("model", MODELS[1:3], ids=IDS[1:3])
def test_options_choose_the_variant_and_its_parameter(model):
    lam, tau = RNG.uniform(0.05, 1.0), RNG.uniform(0.05, 1.0)
    cases = [("imc", ImcOptions("pi", lam), rules.lambda_pi(model, lam)),
             ("imc", ImcOptions(lambda_s=lam), rules.imc_pid(model, lam)),
             ("simc", SimcOptions("pi", tau), rules.simc_pi(model, tau)),
             ("zn", RuleOptions("pi"), rules.ziegler_nichols_pi(model)),
             ("kuhn-fast", RuleOptions("pi"), kuhn.kuhn_pi(model, fast=True)),
             ("kuhn", KuhnOptions("pi"), kuhn.kuhn_pi(model))]
    for method, options, g in cases:
        data = design_controller_file(model, method, LOOP, options)
        p = g.to_parallel()
        assert _parallel_gains(data) == pytest.approx((p.kp, p.ki, p.kd), rel=1e-12), (method, options)
        assert controller_from_dict(data).setpoint_weight_p == g.setpoint_weight_p
        assert (data["Kd"] == 0.0) == (options.controller == "pi")


def test_paper_table1_option_gives_the_printed_gains_in_ideal_form():
    table1 = design_controller_file(PAPER_MODEL, "kuhn", LOOP, KuhnOptions(paper_table1=True))
    assert table1["form"] == "ideal" and table1["paper_table1"] is True
    assert (table1["Kp"], table1["Ki"], table1["Kd"]) == pytest.approx((1.057, 3.125, 0.08016), abs=6e-4)


@pytest.mark.parametrize("model", MODELS[2:4], ids=IDS[2:4])
def test_pidnn_is_the_kuhn_pid_on_the_network_and_metrics_are_its_loop(model):
    loop = DesignLoop(0.005, -8.0, 9.0, 0.4)
    data = design_controller_file(model, "pidnn", loop)
    g = kuhn.kuhn_pid(model)
    net = PidnnController.from_pid(g.kp, g.ki, g.kd, 0.005, u_min_v=-8.0, u_max_v=9.0)
    assert controller_from_dict(data) == net and kind_of(net).name == data["kind"] == "pidnn"
    # The file's metrics are those of the exact loop simulated here, on the file's range and load.
    for name in ("step", "profile", "load"):
        sc = make_scenario(name, load_v=0.4)
        res = simulate_closed_loop(net, model, sc, u_min_v=-8.0, u_max_v=9.0)
        expect = [m.to_dict() for m in response_metrics(res, sc, model, -8.0, 9.0)]
        assert data["metrics"][name] == expect, name


def test_pidnn_opt_runs_the_optimiser_with_the_options_budget():
    from servotune.design.optimise import optimise_pidnn

    data = design_controller_file(PAPER_MODEL, "pidnn-opt", LOOP, FAST)
    direct = optimise_pidnn(PAPER_MODEL, settings=FAST.settings)
    assert controller_from_dict(data) == direct.controller
    timing = {"solve_time_s", "presearch_time_s", "total_time_s", "stage_times_s"}
    ours = {k: v for k, v in data["optimisation"].items() if k not in timing}
    assert ours == {k: v for k, v in direct.to_dict().items() if k not in timing}
    assert ours["start"] == "presearch"  # the budget asked for: the pre-search stage alone


@pytest.mark.parametrize(
    "call,error,message",
    [
        (lambda: design_controller_file(PAPER_MODEL, "nope"), InputError, "unknown design method"),
        (lambda: design_controller_file(PAPER_MODEL, "kuhn", LOOP, ImcOptions()), TypeError, "takes KuhnOptions"),
        (
            lambda: design_controller_file(PAPER_MODEL, "kuhn-fast", LOOP, ImcOptions(lambda_s=0.1)),
            TypeError,
            "takes RuleOptions",
        ),
        (lambda: design_controller_file(PAPER_MODEL, "pidnn", LOOP, form="ideal"), InputError, "--form applies"),
        (lambda: ImcOptions(lambda_s=-1.0), InputError, "positive"),
        (lambda: RuleOptions("pd"), InputError, "pi or pid"),
        (lambda: KuhnOptions("pi", paper_table1=True), InputError, "no PI variant"),
        (lambda: design_controller_file(FopdtModel(1.0, 0.4, 500.0), "zn", LOOP), InputError, "outside|above"),
    ],
    ids=[
        "unknown",
        "wrong-options",
        "subclass-options",
        "form-on-network",
        "lambda",
        "controller",
        "table1-pi",
        "implausible",
    ],
)
def test_refusals(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_no_options_is_the_default_of_methods_without_any():
    assert design_controller_file(PAPER_MODEL, "kuhn-pi", LOOP, NoOptions()) == \
        design_controller_file(PAPER_MODEL, "kuhn-pi", LOOP)
