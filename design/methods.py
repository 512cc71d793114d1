"""Design by method name: the registry of design methods and the controller file each one gives.

``METHODS`` maps a method name (``servotune design --method``) to a :class:`DesignMethod`: the
controller kind it returns, its controller structures (PI, PID, PIDNN), its reference, the frozen
dataclass of its options and the function that designs it. :func:`design_controller_file` designs
by name and returns the controller-file object, the simulated metrics included; ``servotune
design``, ``servotune pipeline``, the reproduction and the notebooks all call it.

A plant with K < 0 is designed on the mirrored plant and inverted (``servotune.design.reverse_acting``),
whatever the method, so the methods themselves only ever see K > 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Generic, Self, TypeVar, cast

from servotune.design.envelope import Envelope, EnvelopeTargets, box_corners, check_envelope, default_envelope
from servotune.design.margins import margins_over
from servotune.design.path_design import design_path_pid, path_verification
from servotune.design.search import SearchSettings
from servotune.design.windows import robust_model_set
from servotune.kernel.contract import Controller
from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.pid import PidController

if TYPE_CHECKING:  # imported where they are used (the builders)
    from servotune.design.kuhn import PidGains
    from servotune.kernel.pidnn import PidnnController

__all__ = ["CONTROLLER_TYPES", "METHODS", "METHOD_NAMES", "PID_ENVELOPE_CANDIDATES", "PID_ENVELOPE_STAGES",
           "PID_ENVELOPE_STARTS", "DesignLoop", "DesignMethod", "Designed", "ImcOptions", "KuhnOptions",
           "MethodOptions", "NoOptions", "PidOptOptions", "PidPathOptions", "PidnnOptOptions", "RuleOptions",
           "SimcOptions", "design_controller_file", "design_method"]

Progress = Callable[[str], None] | None
CONTROLLER_TYPES = ("pi", "pid")


@dataclass(frozen=True)
class DesignLoop:
    """The loop a controller is designed for.

    Attributes
    ----------
    sample_time_s : float
        Ts [s].
    u_min_v, u_max_v : float
        Actuator range [V].
    load_v : float or None
        Input-referred load step of the ``load`` scenario [V]; None: the scenarios' default.
    anti_windup : {"conditional", "clamp", "back-calculation", "none"}
        The PID's anti-windup scheme (``servotune.kernel.pid``), written into the file and used by
        its simulated metrics.
    """

    sample_time_s: float = 0.01
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    load_v: float | None = None
    anti_windup: str = "conditional"


def _check_controller(controller: str | None) -> None:
    if controller is not None and controller not in CONTROLLER_TYPES:
        raise InputError(f"controller must be pi or pid, got {controller!r}")


def _check_seconds(name: str, value: float | None) -> None:
    if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a positive number of seconds, got {value!r}")


@dataclass(frozen=True)
class NoOptions:
    """A method without options (``kuhn-pi``, ``pidnn``)."""

    def mirrored(self) -> NoOptions:
        """The options for the mirrored plant of a reverse-acting design (the same).

        Returns
        -------
        NoOptions
        """
        return self


@dataclass(frozen=True)
class RuleOptions:
    """A published rule with a PI and a PID variant (``kuhn-fast``, ``amigo``, ``zn``, ``cohen-coon``).

    Attributes
    ----------
    controller : {"pi", "pid"} or None
        The variant; None: PID.
    """

    controller: str | None = None

    def __post_init__(self) -> None:
        _check_controller(self.controller)

    def mirrored(self) -> RuleOptions:
        """The options for the mirrored plant of a reverse-acting design (the same).

        Returns
        -------
        RuleOptions
        """
        return self


@dataclass(frozen=True)
class KuhnOptions(RuleOptions):
    """Kuhn's T-sum rule, normal (``kuhn``).

    Attributes
    ----------
    controller : {"pi", "pid"} or None
        The variant; None: PID.
    paper_table1 : bool
        Reproduce the paper's Table 1 (PID, ideal form, TΣ rounded to 0.01 s).
    """

    paper_table1: bool = False

    def __post_init__(self) -> None:
        _check_controller(self.controller)
        if self.paper_table1 and self.controller == "pi":
            raise InputError("the paper's Table 1 is a PID; it has no PI variant")


@dataclass(frozen=True)
class ImcOptions(RuleOptions):
    """The IMC/λ rule (``imc``).

    Attributes
    ----------
    controller : {"pi", "pid"} or None
        The variant; None: PID.
    lambda_s : float or None
        Closed-loop time constant λ [s]; None: the published default.
    """

    lambda_s: float | None = None

    def __post_init__(self) -> None:
        _check_controller(self.controller)
        _check_seconds("lambda_s", self.lambda_s)


@dataclass(frozen=True)
class SimcOptions(RuleOptions):
    """Skogestad's SIMC rule (``simc``).

    Attributes
    ----------
    controller : {"pi", "pid"} or None
        The variant; None: PID.
    tau_c_s : float or None
        Closed-loop time constant τc [s]; None: the published default (τc = L).
    """

    tau_c_s: float | None = None

    def __post_init__(self) -> None:
        _check_controller(self.controller)
        _check_seconds("tau_c_s", self.tau_c_s)


# The 2-DOF PID's search without the paper-grid level descent: for an envelope design the descent
# finds no lower level (bench/envelope_level.py shows why) and costs a third of the time.
PID_ENVELOPE_STAGES = ("presearch", "cma", "polish")
# Its pre-search, and how many of its best (distinct) candidates start a CMA-ES each: the
# feasible set is thin (bench/envelope_level.py), and one start may end a sample short.
PID_ENVELOPE_CANDIDATES = 4000
PID_ENVELOPE_STARTS = 4


@dataclass(frozen=True)
class PidOptOptions:
    """The 2-DOF PID with optimised gains (``pid-opt``; ``servotune.design.optimise.optimise_pid``),
    and what every optimised design shares (:class:`PidnnOptOptions` adds the network's own).

    Attributes
    ----------
    robust : bool
        Optimise the worst case over a model set (``model_set``, else the default grid or ``ci95``).
    ci95 : mapping or None
        With ``robust`` and no ``model_set``: the model file's 95 % intervals of K, T, L.
    model_set : tuple of FopdtModel or None
        The models of the worst case (the nominal model is added when missing).
    settings : SearchSettings or None
        Budgets and stages of the search (``servotune.design.search``); None: the defaults (a
        pid-opt envelope design: ``PID_ENVELOPE_STAGES``, ``_CANDIDATES``, ``_STARTS``).
    envelope : Envelope or None
        Also hold this operating envelope's steps and steady states; None: the paper's scenarios
        only. For pid-opt: the back-calculation PID with b, c, Kt and a set-point filter
        searched; None: conditional integration, c = 0.
    envelope_targets : EnvelopeTargets or None
        pid-opt with an envelope: the nominal model's targets on its steps; None: the envelope's
        nominal targets (``EnvelopeTargets()``). The autotune designs to tighter ones (a margin).
    """

    robust: bool = False
    ci95: Mapping[str, Sequence[float]] | None = None
    model_set: tuple[FopdtModel, ...] | None = None
    settings: SearchSettings | None = None
    envelope: Envelope | None = None
    envelope_targets: EnvelopeTargets | None = None

    def __post_init__(self) -> None:
        if self.model_set is not None:
            object.__setattr__(self, "model_set", tuple(self.model_set))

    def mirrored(self) -> Self:
        """The options for the mirrored plant of a reverse-acting design: K's interval and the
        model set mirrored (the same class).

        Returns
        -------
        PidOptOptions or PidnnOptOptions
        """
        return _mirrored_set(self)


@dataclass(frozen=True)
class PidnnOptOptions(PidOptOptions):
    """The PIDNN with optimised weights (``pidnn-opt``; ``servotune.design.optimise.optimise_pidnn``):
    the fields of :class:`PidOptOptions`, and

    Attributes
    ----------
    tracking_gain : float
        > 0: the network with the I neuron's back-calculation anti-windup of this gain; 0: the paper's.
    initial : PidnnController or None
        An extra start of the search (e.g. the nominal envelope design for the robust one).
    """

    tracking_gain: float = 0.0
    initial: PidnnController | None = None


_Set = TypeVar("_Set", bound=PidOptOptions)


def _mirrored_set(options: _Set) -> _Set:
    """``options`` (with ``ci95`` and ``model_set``) for the mirrored plant: K's interval and the set mirrored."""
    from servotune.design.reverse_acting import mirrored_interval, mirrored_model

    ci = None if options.ci95 is None else {k: (mirrored_interval(v) if k == "K" else v)
                                            for k, v in options.ci95.items()}
    ms = None if options.model_set is None else tuple(mirrored_model(m) for m in options.model_set)
    return replace(options, ci95=ci, model_set=ms)


@dataclass(frozen=True)
class PidPathOptions:
    """The PID with a designed set-point path and a reference governor (``pid-path``;
    :mod:`servotune.design.path_design`). It is always robust: its path is designed over a model set.

    Attributes
    ----------
    ci95 : mapping or None
        Without ``model_set``: the model file's 95 % intervals of K, T, L (else the default grid).
    model_set : tuple of FopdtModel or None
        The robust set (the nominal model is added when missing).
    envelope : Envelope or None
        The envelope the file records and its nominal check judges; None: the default over the set.
    """

    ci95: Mapping[str, Sequence[float]] | None = None
    model_set: tuple[FopdtModel, ...] | None = None
    envelope: Envelope | None = None

    def __post_init__(self) -> None:
        if self.model_set is not None:
            object.__setattr__(self, "model_set", tuple(self.model_set))

    def mirrored(self) -> PidPathOptions:
        """The options for the mirrored plant of a reverse-acting design: K's interval and the set mirrored.

        Returns
        -------
        PidPathOptions
        """
        from servotune.design.reverse_acting import mirrored_interval, mirrored_model

        ci = None if self.ci95 is None else {k: (mirrored_interval(v) if k == "K" else v) for k, v in self.ci95.items()}
        ms = None if self.model_set is None else tuple(mirrored_model(m) for m in self.model_set)
        return replace(self, ci95=ci, model_set=ms)


# The options of some method of the registry (each method names its own class).
MethodOptions = NoOptions | RuleOptions | PidnnOptOptions | PidOptOptions | PidPathOptions


@dataclass(frozen=True)
class Designed:
    """What a method's ``build`` returns: the controller, its form and the file's extra keys."""

    controller: Controller
    form: str
    extra: dict


_O = TypeVar("_O", bound=MethodOptions)  # a method's options class


@dataclass(frozen=True)
class DesignMethod(Generic[_O]):
    """One design method of the registry.

    Attributes
    ----------
    name : str
        The ``--method`` name.
    kind : str
        The controller kind it returns (``servotune.kernel.kinds``).
    structures : tuple of str
        The controller structures it designs, the default first (``PID``, ``PI``, ``PIDNN``).
    reference : str
        Where the rule is published.
    options_type : type
        The frozen dataclass of its options.
    build : callable
        ``build(model, loop, options, progress) -> Designed`` for a model with K > 0.
    """

    name: str
    kind: str
    structures: tuple[str, ...]
    reference: str
    options_type: type[_O]
    build: Callable[[FopdtModel, DesignLoop, _O, Progress], Designed]

    def option_names(self) -> tuple[str, ...]:
        """The fields of ``options_type``.

        Returns
        -------
        tuple of str
        """
        return tuple(f.name for f in fields(self.options_type))


_ANTI_WINDUP_NOTE = "conditional integration and an integral clamped to the actuator range (servotune.kernel.pid)"
_ANTI_WINDUP_NOTES = {
    "clamp": "the integral clamped to the actuator range, no conditional integration (servotune.kernel.pid)",
    "back-calculation": "back-calculation: the integral tracks the saturated command at Kt = tracking_gain_per_s, "
                        "and is clamped to the actuator range (servotune.kernel.pid)",
    "none": "no anti-windup: the linear PID, its integral unbounded (servotune.kernel.pid)"}


def _pid_file(gains: PidGains, info: dict | None, loop: DesignLoop, form: str, paper_table1: bool = False) -> Designed:
    extra: dict = {}
    if info is not None:
        extra["rule_parameters"] = info
    ctrl = gains.controller(loop.sample_time_s, loop.u_min_v, loop.u_max_v)
    extra["rule"] = gains.rule
    extra["anti_windup_note"] = _ANTI_WINDUP_NOTE
    if paper_table1:
        extra["paper_table1"] = True
        extra["notes"] = ["reproduces the paper's Table 1: Kuhn T-sum PID normal, ideal form, "
                          "TΣ rounded to 0.01 s and T_N to 0.01 s"]
    return Designed(ctrl, form, extra)


def _kuhn_builder(fast: bool) -> Callable[[FopdtModel, DesignLoop, RuleOptions, Progress], Designed]:
    def build(model: FopdtModel, loop: DesignLoop, options: RuleOptions, progress: Progress) -> Designed:
        from servotune.design import kuhn

        method = "kuhn-fast" if fast else "kuhn"
        if getattr(options, "paper_table1", False):
            return _pid_file(kuhn.kuhn_paper_table1(model), None, loop, "ideal", paper_table1=True)
        if options.controller == "pi":
            return _pid_file(kuhn.kuhn_pi(model, fast=fast), {"method": method, "controller": "pi"}, loop, "parallel")
        return _pid_file(kuhn.kuhn_pid(model, fast=fast), None, loop, "parallel")
    return build


def _build_kuhn_pi(model: FopdtModel, loop: DesignLoop, options: NoOptions, progress: Progress) -> Designed:
    from servotune.design import kuhn

    return _pid_file(kuhn.kuhn_pi(model), None, loop, "parallel")


def _rule_builder(method: str) -> Callable[[FopdtModel, DesignLoop, RuleOptions, Progress], Designed]:
    def build(model: FopdtModel, loop: DesignLoop, options: RuleOptions, progress: Progress) -> Designed:
        from servotune.design import rules

        gains, info = rules.tune(model, method, options.controller or "pid", getattr(options, "lambda_s", None),
                                 getattr(options, "tau_c_s", None))
        return _pid_file(gains, info, loop, "parallel")
    return build


def _build_pidnn(model: FopdtModel, loop: DesignLoop, options: NoOptions, progress: Progress) -> Designed:
    from servotune.design.kuhn import kuhn_pid
    from servotune.kernel.pidnn import PidnnController

    g = kuhn_pid(model)
    ctrl = PidnnController.from_pid(g.kp, g.ki, g.kd, loop.sample_time_s, u_min_v=loop.u_min_v, u_max_v=loop.u_max_v)
    extra = {"initial_pid": {"Kp": g.kp, "Ki": g.ki, "Kd": g.kd, "form": "parallel", "rule": g.rule},
             "notes": ["PIDNN initialised from the Kuhn PID: equal to the discrete PID while no "
                       "neuron saturates; each neuron saturates where its term alone reaches u_scale"]}
    return Designed(ctrl, "parallel", extra)


def _build_pidnn_opt(model: FopdtModel, loop: DesignLoop, options: PidnnOptOptions, progress: Progress) -> Designed:
    from servotune.kernel.scenarios import DEFAULT_LOAD_V

    try:
        from servotune.design.optimise import optimise_pidnn
    except ImportError as exc:
        raise InputError(
            f"--method pidnn-opt needs servotune.design.optimise, which cannot be imported ({exc})"
        ) from None
    result = optimise_pidnn(model, sample_time_s=loop.sample_time_s, u_min_v=loop.u_min_v, u_max_v=loop.u_max_v,
                            robust=options.robust, model_set=options.model_set, progress=progress,
                            ci95=None if options.ci95 is None else dict(options.ci95), settings=options.settings,
                            load_v=DEFAULT_LOAD_V if loop.load_v is None else loop.load_v,
                            **_shape_options(options))
    extra: dict = {"optimisation": result.to_dict()}
    if options.envelope is not None:
        extra["envelope"] = options.envelope.to_dict()
    return Designed(result.controller, "parallel", extra)


def _build_pid_opt(model: FopdtModel, loop: DesignLoop, options: PidOptOptions, progress: Progress) -> Designed:
    from servotune.design.optimise import optimise_pid
    from servotune.kernel.scenarios import DEFAULT_LOAD_V

    settings = options.settings or SearchSettings()
    if options.envelope is not None:
        settings = replace(settings, stages=settings.stages or PID_ENVELOPE_STAGES,
                           candidates=settings.candidates or PID_ENVELOPE_CANDIDATES,
                           starts=settings.starts or PID_ENVELOPE_STARTS)
    result = optimise_pid(model, sample_time_s=loop.sample_time_s, u_min_v=loop.u_min_v, u_max_v=loop.u_max_v,
                          robust=options.robust, model_set=options.model_set, progress=progress,
                          ci95=None if options.ci95 is None else dict(options.ci95), settings=settings,
                          load_v=DEFAULT_LOAD_V if loop.load_v is None else loop.load_v, envelope=options.envelope,
                          anti_windup="conditional" if options.envelope is None else "back-calculation",
                          envelope_targets=options.envelope_targets)
    extra: dict = {"optimisation": result.to_dict()}
    if options.envelope is not None:
        extra["envelope"] = options.envelope.to_dict()
    return Designed(result.controller, "parallel", extra)


def _build_pid_path(model: FopdtModel, loop: DesignLoop, options: PidPathOptions, progress: Progress) -> Designed:
    models = list(options.model_set) if options.model_set is not None else \
        robust_model_set(model, None if options.ci95 is None else dict(options.ci95))
    design = design_path_pid(model, models, loop.sample_time_s, loop.u_min_v, loop.u_max_v, progress=progress)
    env = options.envelope or default_envelope(models, loop.u_max_v)
    extra: dict = {"path_design": design.to_dict(), "envelope": env.to_dict(),
                   "verification": path_verification(design.controller, model, models, env, loop.u_min_v,
                                                     loop.u_max_v)}
    return Designed(design.controller, "parallel", extra)


def _shape_options(options: PidnnOptOptions) -> dict:
    # Only what is set: a paper-only design makes the very call it always made (tests/golden).
    given = {"envelope": options.envelope, "tracking_gain": options.tracking_gain or None,
             "initial": options.initial}
    return {k: v for k, v in given.items() if v is not None}


_KUHN = 'U. Kuhn, "Eine praxisnahe Einstellregel für PID-Regler: Die T-Summen-Regel", atp 37 (1995) 5, 10–16'
_SHU = ("Shu's 2-3-1 PID-neuron network as the paper states it (section II; see servotune.kernel.pidnn)")


def _rule_reference(method: str) -> str:
    from servotune.design.rules import RULE_VARIANTS

    return RULE_VARIANTS[method]["pid"].reference


def _registry() -> dict[str, DesignMethod]:
    out: dict[str, DesignMethod] = {
        "kuhn": DesignMethod("kuhn", "pid", ("PID", "PI"), _KUHN + " (normal)", KuhnOptions, _kuhn_builder(False)),
        "kuhn-fast": DesignMethod(
            "kuhn-fast", "pid", ("PID", "PI"), _KUHN + " (fast)", RuleOptions, _kuhn_builder(True)
        ),
        "kuhn-pi": DesignMethod("kuhn-pi", "pid", ("PI",), _KUHN + " (PI normal)", NoOptions, _build_kuhn_pi),
    }
    options = {"simc": SimcOptions, "imc": ImcOptions}
    for method in ("simc", "amigo", "zn", "cohen-coon", "imc"):
        out[method] = DesignMethod(method, "pid", ("PID", "PI"), _rule_reference(method),
                                   options.get(method, RuleOptions), _rule_builder(method))
    out["pidnn"] = DesignMethod("pidnn", "pidnn", ("PIDNN",), _SHU + "; initialised from " + _KUHN, NoOptions,
                                _build_pidnn)
    out["pidnn-opt"] = DesignMethod("pidnn-opt", "pidnn", ("PIDNN",),
                                    _SHU + "; weights optimised on the exact hard-saturation loop (CasADi, IPOPT)",
                                    PidnnOptOptions, _build_pidnn_opt)
    out["pid-opt"] = DesignMethod("pid-opt", "pid", ("PID",),
                                  "2-DOF PID (set-point weights; with an envelope, back-calculation anti-windup, "
                                  "Åström & Hägglund) with gains optimised on the exact hard-saturation loop",
                                  PidOptOptions, _build_pid_opt)
    out["pid-path"] = DesignMethod("pid-path", "pid-path", ("PID",),
                                   "PID feedback with a set-point path designed by linear programming over the "
                                   "robust set and a reference governor (servotune.design.path_design)",
                                   PidPathOptions, _build_pid_path)
    return out


METHODS: dict[str, DesignMethod] = _registry()
METHOD_NAMES = tuple(METHODS)


def design_method(name: str) -> DesignMethod:
    """The registered method ``name``, or ``InputError``.

    Parameters
    ----------
    name : str
        A key of ``METHODS``.

    Returns
    -------
    DesignMethod
    """
    if name not in METHODS:
        raise InputError(f"unknown design method {name!r}; choose one of {', '.join(METHODS)}")
    return METHODS[name]


def design_controller_file(model: FopdtModel, method: str, loop: DesignLoop = DesignLoop(),
                           options: MethodOptions | None = None, form: str | None = None,
                           progress: Progress = None) -> dict:
    """Design by ``method`` and return the controller-file object, its simulated metrics included.

    Parameters
    ----------
    model : FopdtModel
        The plant (checked for plausibility at ``loop.sample_time_s``; K < 0 is designed on the
        mirrored plant and inverted).
    method : str
        A key of ``METHODS``.
    loop : DesignLoop
        Ts, the actuator range and the load of the ``load`` scenario.
    options : NoOptions, RuleOptions (or a subclass) or PidnnOptOptions, optional
        An instance of the method's ``options_type``; None: its defaults.
    form : {"parallel", "ideal"}, optional
        The form the gains are written in (methods whose kind has a form); None: the method's
        own (ideal for the paper's Table 1, else parallel).
    progress : callable, optional
        Called with one line of text per stage of a long design.

    Returns
    -------
    dict
        The controller-file object (``servotune.kernel.controller_file``) without ``schema``, with
        ``rule``/``rule_parameters`` or ``optimisation``, ``scaling`` and ``metrics`` (scenario →
        list of segment metrics).
    """
    from servotune.kernel.kinds import kind_named
    from servotune.kernel.model import check_plausible

    spec = design_method(method)
    options = cast(MethodOptions, spec.options_type()) if options is None else options
    if type(options) is not spec.options_type:  # exactly: ImcOptions is a RuleOptions, but kuhn-fast has no λ
        raise TypeError(f"--method {method} takes {spec.options_type.__name__}, got {type(options).__name__}")
    if form is not None and not kind_named(spec.kind).has_form:
        raise InputError("--form applies to PID methods; a PIDNN has weights, not a form")
    try:  # the pipeline designs for the model it identified, which no model file has checked
        check_plausible(model, loop.sample_time_s, allow_negative_gain=True)
    except ValueError as exc:
        raise InputError(
            f"model K {model.gain:g}, T {model.time_constant_s:g} s, L {model.dead_time_s:g} s: {exc}"
        ) from None
    if model.gain < 0:
        return _reverse_acting_file(model, spec, loop, options, form, progress)
    try:
        designed = spec.build(model, loop, options, progress)
    except InputError:
        raise
    except ValueError as exc:  # a rule that cannot be applied to this model
        if spec.kind != "pid":
            raise
        raise InputError(f"--method {method}: {exc}") from None
    return _file(designed.controller, method, model, form or designed.form, designed.extra, loop)


def _file(ctrl: Controller, method: str, model: FopdtModel, form: str, extra: dict, loop: DesignLoop) -> dict:
    from servotune.design.metrics import simulated_metrics
    from servotune.kernel.controller_file import controller_to_dict
    from servotune.kernel.kinds import kind_of

    extra = {**extra, "scaling": kind_of(ctrl).scaling_note(ctrl)}
    if loop.anti_windup != "conditional" and kind_of(ctrl).name == "pid":
        ctrl = replace(cast(PidController, ctrl), anti_windup=loop.anti_windup)
        extra["anti_windup_note"] = _ANTI_WINDUP_NOTES[loop.anti_windup]
    extra["metrics"] = simulated_metrics(ctrl, model, u_min_v=loop.u_min_v, u_max_v=loop.u_max_v, load_v=loop.load_v)
    extra.update(robustness_summary(ctrl, model, Envelope.from_dict(extra["envelope"]) if "envelope" in extra
                                    else None))
    return controller_to_dict(ctrl, method, model, form, **extra)


def robustness_summary(ctrl: Controller, model: FopdtModel, envelope: Envelope | None = None) -> dict:
    """What a controller file records of the small-signal loop and the envelope (``margins``,
    ``envelope_check``): the gain and phase margins, Ms and Mt on the model and on the corners of
    the K ±20 %, T ±20 %, L ±30 % box (:mod:`servotune.design.margins`), and, for a design made
    for an ``envelope``, the nominal envelope check (:func:`servotune.design.envelope.check_envelope`;
    ``servotune simulate --steps`` and the pipeline's report check any controller).

    Parameters
    ----------
    ctrl : Controller
    model : FopdtModel
        The design model (K > 0).
    envelope : Envelope, optional
        The envelope the controller was designed for; None: no envelope check.

    Returns
    -------
    dict
        ``margins`` (absent for a kind without a small-signal form) and, with an envelope,
        ``envelope_check``.
    """
    out: dict = {}
    if model.gain <= 0.0:
        return out  # a reverse-acting design is checked on its mirrored plant
    try:
        out["margins"] = margins_over(ctrl, [model, *box_corners(model)])
    except (TypeError, ValueError) as exc:
        out["margins"] = {"not_computed": str(exc)}  # a kind with no small-signal form, or a huge delay
    if envelope is not None:
        out["envelope_check"] = check_envelope(ctrl, model, envelope).to_dict()
    return out


def _reverse_acting_file(model: FopdtModel, spec: DesignMethod, loop: DesignLoop, options: MethodOptions,
                         form: str | None, progress: Progress) -> dict:
    """``design_controller_file`` for K < 0: designed on the mirrored plant, then inverted
    (``servotune.design.reverse_acting``); the metrics are simulated again on the real, reverse-acting model."""
    from servotune.design.reverse_acting import inverted, mirrored_model, mirrored_range
    from servotune.kernel.controller_file import controller_from_dict
    from servotune.kernel.kinds import kind_named
    from servotune.kernel.scenarios import DEFAULT_LOAD_V

    lo, hi = mirrored_range(loop.u_min_v, loop.u_max_v)
    load = DEFAULT_LOAD_V if loop.load_v is None else loop.load_v
    mirrored_loop = DesignLoop(loop.sample_time_s, lo, hi, -load, loop.anti_windup)
    mirrored = design_controller_file(mirrored_model(model), spec.name, mirrored_loop, options.mirrored(), form,
                                      progress)
    ctrl = inverted(controller_from_dict(mirrored), loop.u_min_v, loop.u_max_v)
    skip = {"schema", "method", "sample_time_s", "u_min_v", "u_max_v", "model", "metrics", "scaling",
            *kind_named(spec.kind).file_keys}
    extra = {k: v for k, v in mirrored.items() if k not in skip}
    if "initial_pid" in extra:
        extra["initial_pid"] = {**extra["initial_pid"],
                                **{k: -extra["initial_pid"][k] for k in ("Kp", "Ki", "Kd")}}
    extra["notes"] = list(extra.get("notes", [])) + [
        f"reverse-acting plant (K = {model.gain:g} < 0): designed for K = {-model.gain:g} with the actuator "
        f"range [{lo:g}, {hi:g}] V, then inverted (u = −u'); metrics simulated on the real plant"]
    return _file(ctrl, spec.name, model, mirrored.get("form", "parallel"), extra, loop)
