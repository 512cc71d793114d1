"""Optimised PIDNN weights and 2-DOF PID gains: the public entry points of the staged search.

Numpy in, numpy out. What a design must achieve is a :class:`servotune.design.problem.TuningProblem`
(model set, windows, targets from the held-input limit of :mod:`servotune.design.zoh_limit`); how it is
searched is :mod:`servotune.design.search` (pre-search, optional CMA-ES, the margin NLP that IPOPT solves
through :mod:`servotune.design._casadi`, the outer loop that tightens targets, the exact-loop polish), with
:class:`servotune.design.search.SearchSettings` instead of keyword flags. Every stage is held to one
judgement, the exact hard-saturation loop of :mod:`servotune.design.exact_loop`.

Nominal: the paper's scenario events on the one model; targets overshoot ≤ 0.5 %, set-point
steps settled by max(⌊1.3·k*⌋, k* + 2) samples, load recovery by 0.3 s, |sse| < 0.5 RPM.
``robust``: the 200 RPM step on every model of the set (default: :func:`robust_model_set`) and
the nominal model's other events; overshoot ≤ 5 % (the NLP's hard bound 4.95 %), the nominal
load recovery by 0.5 s, and the worst settling ratio lowered level by level while every target
holds.

Whatever the search believes, the result is re-simulated with the hard saturations on the
full scenarios by :func:`servotune.kernel.simulate.simulate_closed_loop` and scored by
:func:`servotune.design.metrics.segment_metrics`; those are the numbers :meth:`Optimisation.to_dict`
reports under ``verification``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from servotune.design.envelope import Envelope, EnvelopeTargets
from servotune.design.exact_loop import judge
from servotune.design.problem import TuningProblem, build_problem
from servotune.design.search import PID_BC_SPACE, PID_SPACE, PIDNN_SPACE, SearchSettings, run_search
from servotune.design.windows import SCENARIOS, robust_model_set  # robust_model_set: part of the front end
from servotune.kernel.contract import Controller
from servotune.kernel.errors import InputError
from servotune.kernel.kinds import is_learnable, kind_of
from servotune.kernel.model import FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import DEFAULT_LOAD_V, make_scenario

Progress = Callable[[str], None] | None


# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Verification:
    """Metrics of the hard-saturation full-scenario simulation for every model of the set.

    ``segments[i][scenario]`` is the list of ``SegmentMetrics.to_dict()`` of model i.
    """

    models: tuple
    nominal_index: int
    segments: tuple

    def worst(self) -> dict:
        """Per segment name: worst overshoot %, worst settling ratio, worst |sse| RPM, worst recovery."""
        out: dict[str, dict] = {}
        for per_model in self.segments:
            for segs in per_model.values():
                for s in segs:
                    key = s["name"]
                    slot = out.setdefault(key, {"overshoot_percent": 0.0, "settling_ratio": 0.0,
                                                "abs_steady_state_error_rpm": 0.0, "recovery_time_s": 0.0,
                                                "unsettled_models": 0})
                    if s["overshoot_percent"] is not None:
                        slot["overshoot_percent"] = max(slot["overshoot_percent"], s["overshoot_percent"])
                    if s["settling_ratio"] is None:
                        slot["unsettled_models"] += 1
                    else:
                        slot["settling_ratio"] = max(slot["settling_ratio"], s["settling_ratio"])
                    slot["abs_steady_state_error_rpm"] = max(slot["abs_steady_state_error_rpm"],
                                                             abs(s["steady_state_error_rpm"]))
                    if s.get("recovery_time_s") is not None:
                        slot["recovery_time_s"] = max(slot["recovery_time_s"], s["recovery_time_s"])
        return out

    def nominal(self) -> dict:
        """Per segment name of the nominal model: its metrics dict."""
        out: dict[str, dict] = {}
        for segs in self.segments[self.nominal_index].values():
            for s in segs:
                out.setdefault(s["name"], s)
        return out

    def to_dict(self) -> dict:
        return {"models": [m.to_dict() for m in self.models], "nominal_index": self.nominal_index,
                "nominal": self.nominal(), "worst": self.worst()}


@dataclass(frozen=True)
class Optimisation:
    """An optimised controller (PIDNN or PID), how the staged search found it, verified on the exact loop.

    Attributes
    ----------
    controller : PidnnController or PidController
        The chosen weights (or gains).
    objective : float or None
        IPOPT's objective (s + 1e-4·ITAE, smoothed loop) of the solve that produced the returned
        candidate's IPOPT ancestor; None if no IPOPT solve did.
    solve_time_s, presearch_time_s, total_time_s : float
        The IPOPT stages (``ipopt`` + ``tighten``), the pre-search, everything including
        verification [s].
    iterations : int
        IPOPT iterations of that solve.
    status : str
        IPOPT's return status of that solve ("no IPOPT stage" if none).
    start : str
        The stages that produced the returned candidate, e.g. "presearch+ipopt+tighten".
    start_weights : tuple
        Unused (kept for the file format); empty.
    robust : bool
    model_set : tuple of FopdtModel
        The models optimised over (one for nominal).
    candidates : int
        Loop sets the exact judgement simulated.
    verification : Verification
        Hard-saturation full-scenario metrics of the result for every model of the set.
    starts : tuple of str
        The origin of every candidate the last stage held.
    polish : tuple
        (margin, worst ratio) of the returned candidate by the exact judgement on the windows.
    cma_time_s : float
        The CMA-ES stage [s] (0 when it is off).
    targets : tuple of dict
        Per window: event, model index, held-input limit k*, sampled bound, target sample, settled sample.
    stage_times_s : dict
        Wall time of each stage [s]; ``nlp_build_s`` in it is the one build of the margin NLP.
    ipopt_statuses : tuple of str
        Status of every IPOPT solve of the search, in order.
    """

    controller: Controller
    objective: float | None
    solve_time_s: float
    presearch_time_s: float
    total_time_s: float
    iterations: int
    status: str
    start: str
    start_weights: tuple
    robust: bool
    model_set: tuple
    candidates: int
    verification: Verification
    starts: tuple = field(default=())
    polish: tuple = (math.nan, math.nan)
    cma_time_s: float = 0.0
    targets: tuple = ()
    stage_times_s: dict = field(default_factory=dict)
    ipopt_statuses: tuple = ()

    def to_dict(self) -> dict:
        """JSON-ready summary (the controller's weights, timings, the model set, verified metrics)."""
        out = {
            "objective": self.objective, "solve_time_s": self.solve_time_s,
            "presearch_time_s": self.presearch_time_s, "cma_time_s": self.cma_time_s,
            "total_time_s": self.total_time_s,
            "iterations": self.iterations, "status": self.status, "start": self.start,
            "start_weights": list(self.start_weights), "robust": self.robust,
            "model_set": [m.to_dict() for m in self.model_set], "candidates": self.candidates,
            "starts": list(self.starts), "verification": self.verification.to_dict(),
            "judgement": {"margin": _finite(self.polish[0]), "worst_ratio": _finite(self.polish[1]),
                          "meaning": "exact hard-saturation loop on the design windows: margin = worst over "
                                     "windows of max |e|/band from the target sample on, overshoot/target and "
                                     "|sse|/0.45 RPM (<= 1: every target met); worst settling ratio to the "
                                     "sampled continuous bound"},
            "targets": [dict(t) for t in self.targets], "stage_times_s": dict(self.stage_times_s),
            "ipopt_statuses": list(self.ipopt_statuses),
        }
        ctrl = self.controller
        kind = kind_of(ctrl)  # "weights" for a network, "gains" for a PID (servotune.kernel.kinds)
        out[kind.parameters_key] = kind.parameters(ctrl)
        return out


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


# The brief's names: one result type for both controller families.
PidnnOptimisation = Optimisation
PidOptimisation = Optimisation


# ---------------------------------------------------------------------------------------------
# Public entry points


def _check_inputs(model: object, sample_time_s: float, u_min_v: float, u_max_v: float) -> None:
    if not isinstance(model, FopdtModel):
        raise InputError(f"expected an FopdtModel, got {type(model).__name__}")
    for name, value in (("sample_time_s", sample_time_s), ("u_min_v", u_min_v), ("u_max_v", u_max_v)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value!r}")
    if sample_time_s <= 0.0:
        raise InputError(f"sample_time_s must be > 0, got {sample_time_s}")
    if not u_min_v < u_max_v:
        raise InputError(f"u_min_v ({u_min_v}) must be < u_max_v ({u_max_v})")


def _model_set(model: FopdtModel, robust: bool, model_set: Sequence[FopdtModel] | None,
               ci95: dict | None) -> tuple[list[FopdtModel], int]:
    if model_set is not None:
        models = list(model_set)
        if not models or not all(isinstance(m, FopdtModel) for m in models):
            raise InputError("model_set must be a non-empty list of FopdtModel")
    elif robust:
        models = robust_model_set(model, ci95)
    else:
        models = [model]
    if model not in models:
        models = [model] + models
    if any(np.sign(m.gain) != np.sign(model.gain) for m in models):
        raise InputError("every model of the set must have the gain sign of the nominal model")
    return models, models.index(model)


def verify(controller: Controller, models: Sequence[FopdtModel], nominal_index: int = 0,
           u_min_v: float = -10.0, u_max_v: float = 10.0, load_v: float = DEFAULT_LOAD_V) -> Verification:
    """Simulate ``controller`` on the full scenarios (hard saturation) for every model; score them.

    Uses :func:`servotune.kernel.simulate.simulate_closed_loop` (all models at once) and
    :func:`servotune.design.metrics.segment_metrics`.

    Parameters
    ----------
    controller : Controller
        The controller to simulate (a PID or a PIDNN of the kernel).
    models : sequence of FopdtModel
        The plants it is simulated on.
    nominal_index : int
        Which of ``models`` is the nominal one.
    u_min_v, u_max_v : float
        Actuator range [V] (the hard saturation).
    load_v : float
        The load step of the ``load`` scenario [V].

    Returns
    -------
    Verification
        Every scenario's segment metrics for every model.
    """
    from servotune.design.metrics import segment_metrics
    from servotune.kernel.simulate import simulate_closed_loop

    models = list(models)
    per_model: list[dict] = [dict() for _ in models]
    for name in SCENARIOS:
        scenario = make_scenario(name, load_v) if name == "load" else make_scenario(name)
        resp = simulate_closed_loop(controller, models if len(models) > 1 else models[0], scenario,
                                    u_min_v=u_min_v, u_max_v=u_max_v)
        y = np.atleast_2d(resp.y_v)
        u = np.atleast_2d(resp.u_v)
        for i, m in enumerate(models):
            segs = segment_metrics(resp.t_s, resp.r_v, y[i], u[i], scenario, m, u_min_v, u_max_v)
            per_model[i][name] = [s.to_dict() for s in segs]
    return Verification(tuple(models), nominal_index, tuple(per_model))




def _report(progress: Progress, text: str) -> None:
    if progress is not None:
        progress(text)


def _targets_table(problem: TuningProblem, settle_k: np.ndarray) -> tuple:
    out = []
    for j, w in enumerate(problem.windows):
        s = settle_k[j]
        out.append({"event": w.event.name, "model_index": w.model_index, "limit_samples": problem.limit_k[j],
                    "bound_samples": problem.bound_k[j], "target_sample": w.target_k,
                    "settled_sample": int(s) if math.isfinite(s) else None})
    return tuple(out)


def _design(space, model: FopdtModel, sample_time_s: float, u_min_v: float, u_max_v: float, robust: bool,
            model_set, ci95, load_v: float, settings: SearchSettings, progress: Progress, limits: tuple,
            to_controller: Callable, extra: tuple = (), verify_result: bool = True,
            envelope: Envelope | None = None, envelope_targets: EnvelopeTargets | None = None) -> Optimisation:
    t_start = time.perf_counter()
    _check_inputs(model, sample_time_s, u_min_v, u_max_v)
    robust = robust or model_set is not None
    models, nominal_index = _model_set(model, robust, model_set, ci95)
    problem = build_problem(models, nominal_index, sample_time_s, limits, load_v, robust, envelope,
                            dense=not space.has_nlp, envelope_targets=envelope_targets)
    if not any(problem.is_setpoint(j) for j in range(len(problem.windows))):
        raise InputError("no scenario step can be settled with this input range: nothing to optimise")
    result = run_search(problem, space, settings, progress, extra)
    cand = result.best
    controller = to_controller(cand.params)
    j = judge(lambda c, w: space.batch(c, w, problem), cand.params[None, :], problem.windows,
              problem.holds if space.has_nlp else (),
              problem.limits, sample_time_s)
    if verify_result:
        _report(progress, f"verifying on the full scenarios for {len(models)} model(s)")
        verification = verify(controller, models, nominal_index, u_min_v, u_max_v, load_v)
    else:
        verification = Verification(tuple(models), nominal_index, ())
    times = dict(result.times_s)
    times["nlp_build_s"] = result.nlp_build_s
    status, objective, iterations = cand.ipopt if cand.ipopt else ("no IPOPT stage", None, 0)
    total = time.perf_counter() - t_start
    _report(progress, f"done in {total:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()) + ")")
    return Optimisation(controller, objective, times.get("ipopt", 0.0) + times.get("tighten", 0.0),
                        times.get("presearch", 0.0), total, int(iterations), status, "+".join(cand.origin), (),
                        robust, tuple(models), result.evaluations, verification,
                        tuple("+".join(c.origin) for c in result.candidates), (cand.margin, cand.worst_ratio),
                        times.get("cma", 0.0), _targets_table(problem, j.settle_k[0]), times,
                        result.ipopt_statuses)


def optimise_pidnn(model: FopdtModel, sample_time_s: float = 0.01, u_min_v: float = -10.0,
                   u_max_v: float = 10.0, robust: bool = False, model_set: Sequence[FopdtModel] | None = None,
                   progress: Progress = None, initial: np.ndarray | PidnnController | None = None,
                   ci95: dict | None = None, load_v: float = DEFAULT_LOAD_V,
                   settings: SearchSettings | None = None, seed: int | None = None, y_scale_v: float = 10.0,
                   u_scale_v: float = 10.0, envelope: Envelope | None = None,
                   tracking_gain: float = 0.0) -> PidnnOptimisation:
    """Optimise the nine PIDNN weights for ``model`` (or the worst model of a set); see module doc.

    Parameters
    ----------
    model : FopdtModel
        The identified (nominal) model.
    sample_time_s : float
        Ts [s] of the controller.
    u_min_v, u_max_v : float
        Actuator range [V].
    robust : bool
        Optimise the worst case over ``model_set`` (default: :func:`robust_model_set`).
    model_set : list of FopdtModel, optional
        The models for ``robust`` (the nominal model is added if missing). Given without
        ``robust``, it is used for the worst case too.
    progress : callable, optional
        Receives one-line progress messages while it runs.
    initial : PidnnController or 9 weights, optional
        An extra start, judged with the pre-search's best.
    ci95 : dict, optional
        The model file's 95 % intervals, for the default robust set.
    load_v : float
        The load step of the ``load`` scenario [V].
    settings : SearchSettings, optional
        Stages and budgets (default: the mode's stage list, see :mod:`servotune.design.search`).
    seed : int, optional
        Overrides ``settings.seed`` (the result is reproducible for a given seed).
    y_scale_v, u_scale_v : float
        The network's input and output scales [V].
    envelope : Envelope, optional
        Also hold the operating envelope's steps and steady states
        (:func:`servotune.design.problem.envelope_windows`, :func:`~servotune.design.problem.envelope_holds`).
    tracking_gain : float
        > 0: the network with the I neuron's back-calculation anti-windup of this gain
        (:class:`servotune.kernel.pidnn.PidnnController`); 0: the paper's network.

    Returns
    -------
    PidnnOptimisation
        With ``verification`` from the exact simulation.
    """
    settings = settings or SearchSettings()
    if seed is not None:
        settings = dataclasses.replace(settings, seed=int(seed))
    if not (math.isfinite(tracking_gain) and 0.0 <= tracking_gain <= 1.0):
        raise InputError(f"tracking_gain must be in [0, 1], got {tracking_gain!r}")
    limits: tuple = (float(y_scale_v), float(u_scale_v), float(u_min_v), float(u_max_v))
    if tracking_gain:
        limits += (float(tracking_gain),)
    aw = ("back-calculation", float(tracking_gain)) if tracking_gain else ("clamp", 0.0)
    extra: tuple[tuple[str, np.ndarray], ...] = ()
    if initial is not None:
        w_init = np.asarray(initial.weights if is_learnable(initial) else initial, dtype=float)
        if w_init.shape != (9,) or not np.all(np.isfinite(w_init)):
            raise InputError("initial must be a PidnnController or 9 finite weights")
        w_init = w_init.copy()
        w_init[3] = -w_init[2]
        extra = (("initial", w_init),)

    def to_controller(w: np.ndarray) -> PidnnController:
        return PidnnController(tuple(map(tuple, w[:6].reshape(3, 2))), tuple(w[6:]), sample_time_s, y_scale_v,
                               u_scale_v, u_min_v, u_max_v, *aw)

    return _design(PIDNN_SPACE, model, sample_time_s, u_min_v, u_max_v, robust, model_set, ci95, load_v,
                   settings, progress, limits, to_controller, extra, envelope=envelope)


def optimise_pid(model: FopdtModel, sample_time_s: float = 0.01, u_min_v: float = -10.0,
                 u_max_v: float = 10.0, robust: bool = False, model_set: Sequence[FopdtModel] | None = None,
                 progress: Progress = None, ci95: dict | None = None, load_v: float = DEFAULT_LOAD_V,
                 settings: SearchSettings | None = None, seed: int | None = None,
                 verify_result: bool = True, envelope: Envelope | None = None,
                 anti_windup: str = "conditional", envelope_targets: EnvelopeTargets | None = None) -> Optimisation:
    """The comparison: 2-DOF PID gains on the same problem, judgement and stages as the PIDNN.

    The PID of :mod:`servotune.kernel.pid` with set-point weight b on P, derivative on measurement
    (c = 0) and conditional integration. Conditional integration is a logical switch, so this
    family has no margin NLP: its improving step in the ``tighten`` outer loop is the exact-loop
    polish; every other stage is the PIDNN's.

    Parameters
    ----------
    model : FopdtModel
        The identified (nominal) model.
    sample_time_s : float
        Ts [s] of the controller.
    u_min_v, u_max_v : float
        Actuator range [V].
    robust : bool
        Optimise the worst case over ``model_set`` (default: :func:`robust_model_set`).
    model_set : list of FopdtModel, optional
        The models for ``robust`` (the nominal model is added if missing). Given without
        ``robust``, it is used for the worst case too.
    progress : callable, optional
        Receives one-line progress messages while it runs.
    ci95 : dict, optional
        The model file's 95 % intervals, for the default robust set.
    load_v : float
        The load step of the ``load`` scenario [V].
    settings : SearchSettings, optional
        Stages and budgets (default: the mode's stage list, see :mod:`servotune.design.search`).
    seed : int, optional
        Overrides ``settings.seed`` (the result is reproducible for a given seed).
    verify_result : bool
        Run :func:`verify` on the result; False leaves ``verification`` without segments.
    envelope : Envelope, optional
        Also hold the operating envelope's steps (:func:`servotune.design.problem.envelope_windows`).
    anti_windup : {"conditional", "back-calculation"}
        "conditional": (Kp, Ki, Kd, b) with c = 0, the comparison; "back-calculation": also the
        derivative's set-point weight c, the tracking gain Kt and the lead-lag set-point filter
        (Tf, a) are searched
        (:data:`servotune.design.search.PID_BC_SPACE`), the family an envelope design needs: its
        large steps are decided by the anti-windup, its small ones by b and c.
    envelope_targets : EnvelopeTargets, optional
        The nominal model's targets on the envelope's steps (default: ``EnvelopeTargets()``); tighter
        ones design to a margin.

    Returns
    -------
    Optimisation
        ``controller`` is a :class:`servotune.kernel.pid.PidController`; ``status`` "no IPOPT stage".
    """
    if anti_windup not in ("conditional", "back-calculation"):
        raise InputError(f"anti_windup must be 'conditional' or 'back-calculation', got {anti_windup!r}")
    settings = settings or SearchSettings()
    if seed is not None:
        settings = dataclasses.replace(settings, seed=int(seed))
    limits = (10.0, 10.0, float(u_min_v), float(u_max_v))

    back = anti_windup == "back-calculation"

    def to_controller(g: np.ndarray) -> PidController:
        return PidController(float(g[0]), float(g[1]), float(g[2]), sample_time_s, u_min_v, u_max_v,
                             setpoint_weight_p=float(g[3]), setpoint_weight_d=float(g[4]) if back else 0.0,
                             anti_windup=anti_windup, tracking_gain_per_s=float(g[5]) if back else None,
                             setpoint_filter_s=float(g[6]) if back else 0.0,
                             setpoint_lead=float(g[7]) if back else 1.0)

    return _design(PID_BC_SPACE if back else PID_SPACE, model, sample_time_s, u_min_v, u_max_v, robust, model_set,
                   ci95, load_v, settings, progress, limits, to_controller, verify_result=verify_result,
                   envelope=envelope, envelope_targets=envelope_targets)
