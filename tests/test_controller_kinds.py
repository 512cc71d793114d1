"""The controller-kind registry: the two kinds through it, and a third kind added in one place."""

import ast
import contextlib
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest

from servotune.cli import main
from servotune.kernel import kinds
from servotune.kernel.controller_file import (
    controller_from_dict,
    controller_to_dict,
    load_controller_file,
    write_controller_file,
)
from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import simulate_closed_loop

ROOT = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(9)


class PState(tuple):
    """No state: a proportional controller remembers nothing."""


@dataclasses.dataclass(frozen=True)
class ProportionalController:
    """u = clip(kp·(r − y) + bias_v): the third kind of these tests, on the step contract."""

    kp: float
    bias_v: float = 0.0
    sample_time_s: float = 0.01
    u_min_v: float = -10.0
    u_max_v: float = 10.0

    def initial_state(self, r=0.0, y=0.0, u=0.0):
        return PState()

    def step(self, state, r, y):
        return float(np.clip(self.kp * (r - y) + self.bias_v, self.u_min_v, self.u_max_v)), state


def _p_kind() -> kinds.ControllerKind:
    """The ONE place a new kind is described: everything below goes through it."""
    return kinds.ControllerKind(
        name="p", type=ProportionalController,
        from_dict=lambda data, where, c: ProportionalController(
            kinds.file_number(data, "Kp", where), kinds.file_number(data, "bias_v", where, 0.0),
            c.sample_time_s, c.u_min_v, c.u_max_v),
        to_dict=lambda ctrl, form: {"kind": "p", "Kp": ctrl.kp, "bias_v": ctrl.bias_v},
        file_keys=("kind", "Kp", "bias_v"),
        parameters_key="gains", parameters=lambda ctrl: {"Kp": ctrl.kp, "bias_v": ctrl.bias_v},
        mat_variables=lambda ctrl, data: {"Kp": ctrl.kp, "bias": ctrl.bias_v, "form": "p"},
        inverted=lambda ctrl, lo, hi: dataclasses.replace(ctrl, kp=-ctrl.kp, bias_v=-ctrl.bias_v,
                                                         u_min_v=lo, u_max_v=hi),
        scaling_note=lambda ctrl: {"r_y": "tacho volts", "u": "volts"})


@pytest.fixture
def p_kind():
    kind = kinds.register_kind(_p_kind())
    yield kind
    kinds.unregister_kind("p")


@pytest.fixture
def model_file(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(json.dumps({"schema": "servotune.model/1", "K": 0.946, "T": 0.4425, "L": 0.0325}))
    return path


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _random_pid():
    kp, ki, kd = RNG.uniform(0.2, 3.0), RNG.uniform(0.5, 5.0), RNG.uniform(0.0, 0.2)
    return PidController(kp, ki, kd, 0.01, -10.0, 10.0, setpoint_weight_p=RNG.uniform(0.3, 1.0),
                         derivative_filter_n=RNG.choice([None, 20.0]))


def _random_pidnn():
    w = RNG.uniform(-2.0, 2.0, 9)
    return PidnnController(w[:6].reshape(3, 2), w[6:], 0.01, 10.0, 10.0, -10.0, 10.0)


def _random_path():
    from servotune.kernel.path_pid import PathPidController

    return PathPidController(RNG.uniform(1.0, 5.0), RNG.uniform(1.0, 20.0), RNG.uniform(0.0, 0.1),
                             RNG.uniform(0.0, 10.0), tuple(RNG.normal(0.0, 1.0, 12)), tuple(RNG.normal(0.0, 1.0, 40)),
                             RNG.uniform(5.0, 10.0), 0.01, -10.0, 10.0)


@pytest.mark.parametrize("make", [_random_pid, _random_pidnn, _random_path], ids=["pid", "pidnn", "pid-path"])
@pytest.mark.parametrize("form", ["parallel", "ideal"])
def test_file_round_trip_of_the_registered_kinds(make, form):
    ctrl = make()
    kind = kinds.kind_of(ctrl)
    if form == "ideal" and not kind.has_form:
        pytest.skip("a network has no form")
    back = controller_from_dict(json.loads(json.dumps(controller_to_dict(ctrl, "m", form=form))))
    assert type(back) is type(ctrl)
    for f in dataclasses.fields(ctrl):
        a, b = getattr(ctrl, f.name), getattr(back, f.name)
        if a is None or isinstance(a, str):
            assert a == b, f.name
        else:
            np.testing.assert_allclose(np.asarray(b, dtype=float), np.asarray(a, dtype=float), rtol=1e-12)


def test_registry_answers_for_the_two_kinds():
    assert kinds.kind_names()[:2] == ("pid", "pidnn")
    assert kinds.is_learnable(_random_pidnn()) and not kinds.is_learnable(_random_pid())
    assert not kinds.is_learnable(object())
    with pytest.raises(TypeError, match="not a registered"):
        kinds.kind_of(ProportionalController(1.0))
    with pytest.raises(InputError, match="'kind' must be one of"):
        kinds.kind_named("p", "f.json")
    with pytest.raises(ValueError, match="registered already"):
        kinds.register_kind(dataclasses.replace(kinds.PID, name="pid2"))  # PidController again


def test_a_third_kind_goes_through_files_export_inversion_and_the_cli(p_kind, tmp_path, model_file):
    from servotune.design.export_mat import controller_mat_variables
    from servotune.design.reverse_acting import inverted, mirrored_model, mirrored_range

    ctrl = ProportionalController(1.7, 0.4, 0.01, -6.0, 9.0)
    model = FopdtModel(0.946, 0.4425, 0.0325)
    data = controller_to_dict(ctrl, "by-hand", model)
    path = tmp_path / "p.json"
    write_controller_file(path, data)
    back, read = load_controller_file(path)
    assert back == ctrl and read["kind"] == "p"
    mat = controller_mat_variables(data)
    assert (mat["Kp"], mat["bias"], mat["Ts"], mat["u_min"], mat["K"]) == (1.7, 0.4, 0.01, -6.0, 0.946)
    # Inversion: on the reverse-acting plant the inverted controller gives the same y, with u = −u'.
    lo, hi = mirrored_range(-10.0, 10.0)
    designed = dataclasses.replace(ctrl, u_min_v=lo, u_max_v=hi)
    inv = inverted(designed, -10.0, 10.0)
    reverse = mirrored_model(model)
    a = simulate_closed_loop(designed, model, make_scenario("step"), u_min_v=lo, u_max_v=hi)
    b = simulate_closed_loop(inv, reverse, make_scenario("step"))
    np.testing.assert_allclose(b.y_v, a.y_v, atol=1e-12)
    np.testing.assert_allclose(b.u_v, -a.u_v, atol=1e-12)
    # It cannot learn: the runtime refuses it by capability.
    from servotune.runtime.controllers import with_learning

    with pytest.raises(InputError, match="--learn needs a PIDNN"):
        with_learning(ctrl)
    # The commands read it through the registry, and simulate it as the independent loop above.
    code, out, err = _run(["simulate", str(model_file), str(path), "--json"])
    assert code == 0, err
    res = simulate_closed_loop(ctrl, model, make_scenario("step"), u_min_v=-6.0, u_max_v=9.0)
    from servotune.design.metrics import response_metrics

    expect = [m.to_dict() for m in response_metrics(res, make_scenario("step"), model, -6.0, 9.0)]
    got = json.loads(out)
    assert got["kind"] == "p" and [s["settling_time_s"] for s in got["segments"]] == \
        [s["settling_time_s"] for s in expect]
    code, out, err = _run(["simulate", str(model_file), str(path)])
    assert code == 0 and "p: Kp 1.7  bias_v 0.4" in out
    code, _, err = _run(["run", str(path), "--backend", "sim", "--model", str(model_file), "--duration", "0.5",
                         "-o", str(tmp_path / "log.csv"), "--learn"])
    assert code == 2 and err.startswith("error: --learn needs a PIDNN") and err.count("\n") == 1
    code, out, err = _run(["run", str(path), "--backend", "sim", "--model", str(model_file), "--duration", "0.5",
                           "-o", str(tmp_path / "log.csv"), "--json"])
    assert code == 0, err


def test_the_kind_is_gone_once_unregistered(tmp_path):
    kinds.register_kind(_p_kind())
    kinds.unregister_kind("p")
    with pytest.raises(InputError, match="'kind' must be one of"):
        controller_from_dict({"kind": "p", "Kp": 1.0, "sample_time_s": 0.01})


# The modules that used to dispatch on the two classes; they must ask the registry.
DISPATCH_FREE = ["servotune/kernel/controller_file.py", "servotune/commands/design.py",
                 "servotune/commands/reproduce.py", "design/reverse_acting.py", "design/export_mat.py",
                 "design/optimise.py", "design/methods.py", "runtime/controllers.py", "runtime/learning.py",
                 "servotune/pipeline.py", "servotune/reproduction.py"]


@pytest.mark.parametrize("path", DISPATCH_FREE)
def test_no_isinstance_dispatch_on_the_controller_classes(path):
    tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance" and len(node.args) == 2:
            names = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
            if names & {"PidController", "PidnnController"}:
                bad.append(node.lineno)
    assert not bad, f"{path}: isinstance on a controller class at lines {bad}"
