"""Autotune: probe → step experiment → identify → robust design → verified closed-loop runs that narrow the model.

The application layer above ``sysid``, ``design`` and ``runtime``: it sees the plant only through
the logs of the runs it makes (a simulated plant's truth stays inside its backend).

Steps of :func:`autotune` (each rig step through :func:`servotune.runtime.loop.run`, the safe run path of
``servotune run``: the loop's safety guard, 0 V at the end of every run, SIGINT, SIGTERM, SIGHUP and
SIGQUIT end the run at 0 V and the autotune with it). Every rig step's final 0 V write is checked
(:func:`check_rig_step`): if it failed, the output may still be driven, nothing more is run (no
rest, no experiment that would start from a motor that is not at rest) and the result says so
(``AutotuneResult.output_may_be_v``, or ``RigStepFailed`` for the open-loop steps):

1. *probe*: a short open-loop step of half the set-point's voltage (the gain is not known yet),
   identified roughly; from it the *step experiment*: a step from rest to the input that holds
   the set-point, long enough for 10 (T + L) of the probe model, within the clamp. Identified by
   the output-error fit of :func:`servotune.sysid.identify.identify`, with its 95 % intervals.
2. *robust design* over the interval box widened by ``first_margin`` (unmodelled change: a rig
   drifts more than one record's intervals say): the PIDNN optimised for the worst case over the
   box's eight corners and its centre (:func:`servotune.design.optimise.optimise_pidnn` with a model set),
   *verified* by simulating the run's profile on those nine models (:func:`predicted_metrics`:
   every step settles, the first step within the overshoot ceiling on every model and the whole
   profile on the centre).
3. *closed-loop run* of the verified controller over the profile (set-point, 2 × set-point,
   set-point), logged; its metrics against the physical limit (:mod:`servotune.design.bounds`) of the plant
   identified from that very log by the indirect closed-loop method of
   :func:`servotune.sysid.closed_loop.fit_closed_loop` (the known controller simulated in the loop with the
   candidate model from the recorded set-point alone, fitting y and u; consistent because the
   set-point does not depend on the noise, see that module). The settling and overshoot are
   separated from the sensor noise by that fit (:func:`run_metrics`): a tacho's noise peaks read
   as overshoot and late band exits in the raw log, by more than a 1 % ceiling at 1 RPM. The
   overshoot ceiling, a safety limit, is held on the raw peak.
4. *narrow*: the new box is the previous one intersected with the new intervals widened by
   ``narrow_margin`` (if they do not overlap, the plant has changed: the new box alone). The
   redesign is the nominal design for the closed-loop estimate (``optimise_pidnn`` on one model:
   overshoot target 0.5 %), verified on the narrowed box's nine models; if that verification
   fails, the robust design over the narrowed box. Steps 3–4 repeat while the measured settling
   ratio (the mean over the profile's steps) improves by ``improvement`` and every run ends
   normally within the ceiling, at most ``max_iterations`` closed-loop runs.

Roll-back: a run that faults, is stopped, leaves a step unsettled or overshoots past the ceiling
ends the autotune, and the final controller is the best one that has run safely (the *last
verified* controller). Why a nominal design for the narrowed set: the closed-loop intervals are a
few per mille wide, and the robust search (built for ±20 %) trades overshoot up to its 5 % bound
for speed; on a box this small the nominal design is both faster to compute and closer to the
limit, and the nine-model verification shows whether the box still holds it.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from servotune.design.envelope import TRACKING_GAIN, check_envelope, default_envelope
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel

AUTOTUNE_SCHEMA = "servotune.autotune/1"
PARAMETERS = ("K", "T", "L")
Progress = Callable[[str], None] | None


@dataclass(frozen=True)
class AutotuneSettings:
    """What the autotune aims at and the limits it keeps.

    Attributes
    ----------
    setpoint_rpm : float
        The operating point [RPM]; the profile holds it, twice it, then it again.
    band_percent : float
        Settling band of the measured metrics [% of the step] (the design's band is 2 %).
    sample_time_s : float
        Ts of every run and controller [s].
    u_limit_v : float
        Clamp of the command to ±u_limit_v [V] (also the designs' actuator range).
    slew_v_per_s : float or None
        Largest |du/dt| of the command [V/s] (None: no limit).
    max_consecutive_late : int or None
        Late cycles in a row that end a run (paced runs).
    overshoot_ceiling_percent : float
        No verified design and no run may overshoot more on any set-point step [%].
    max_iterations : int
        Closed-loop runs at most.
    first_margin : tuple of float
        Relative widening (K, T, L) of the step experiment's 95 % intervals for the first design.
    narrow_margin : tuple of float
        Relative widening (K, T, L) of each closed-loop identification's intervals.
    improvement : float
        A run counts as better when its settling ratio is below (1 − improvement) × the best's.
    probe_s, step_at_s, segment_s : float
        Length of the probe, time of the steps in the open-loop records, and the hold of each
        set-point of the closed-loop profile [s].
    rest_s : float
        Wait at 0 V before each rig run (not on the simulated backend), for the motor to stop [s].
    robust_candidates, robust_tighten_steps : int or None
        Pre-search size and outer-loop levels of the robust designs (None: the design's defaults).
    nominal_candidates : int or None
        Pre-search size of the nominal redesigns (None: the design's default).
    closed_loop_noise_draws : int
        Noise sequences of the closed-loop covariance (``servotune.sysid.closed_loop``).
    envelope : bool
        Design for the operating envelope of the model set (``servotune.design.envelope``: every
        set-point and step size up to what the box holds with 10 % headroom), with the I neuron's
        back-calculation, so that ``setpoint_rpm`` only places the experiments; and predict the
        envelope check on the box's centre. False (the library default, and the tests' cheap
        designers): the paper's scenarios only. ``servotune autotune`` sets it.
    follow_check : bool
        Check each rig step's reading against its model (the step experiment: the probe's; a
        closed-loop run: its design model; ``servotune.runtime.follow``).
    """

    setpoint_rpm: float = 200.0
    band_percent: float = 2.0
    sample_time_s: float = 0.01
    u_limit_v: float = 10.0
    slew_v_per_s: float | None = None
    max_consecutive_late: int | None = 5
    overshoot_ceiling_percent: float = 5.0
    max_iterations: int = 5
    first_margin: tuple = (0.10, 0.10, 0.20)
    narrow_margin: tuple = (0.01, 0.01, 0.02)
    improvement: float = 0.02
    probe_s: float = 2.0
    step_at_s: float = 0.5
    segment_s: float = 5.0
    rest_s: float = 3.0
    robust_candidates: int | None = None
    robust_tighten_steps: int | None = None
    nominal_candidates: int | None = None
    closed_loop_noise_draws: int = 32
    envelope: bool = False
    follow_check: bool = True

    def __post_init__(self) -> None:
        def positive(name: str, hi: float | None = None) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0 \
                    or (hi is not None and v > hi):
                raise ValueError(f"{name} must be a number in (0, {hi if hi is not None else 'inf'}], got {v!r}")

        for name, hi in (("setpoint_rpm", 1000.0), ("band_percent", 20.0), ("sample_time_s", 1.0),
                         ("u_limit_v", 10.0), ("overshoot_ceiling_percent", 100.0), ("probe_s", 600.0),
                         ("segment_s", 600.0), ("step_at_s", 600.0)):
            positive(name, hi)
        if self.slew_v_per_s is not None:
            positive("slew_v_per_s")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 20):
            raise ValueError(f"max_iterations must be an integer in [1, 20], got {self.max_iterations!r}")
        for name in ("first_margin", "narrow_margin"):
            m = getattr(self, name)
            if len(m) != 3 or not all(isinstance(v, (int, float)) and 0.0 <= v < 1.0 for v in m):
                raise ValueError(f"{name} must be three fractions (K, T, L) in [0, 1), got {m!r}")
        if not 0.0 <= self.improvement < 1.0:
            raise ValueError(f"improvement must be in [0, 1), got {self.improvement!r}")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0.0):
            raise ValueError(f"rest_s must be >= 0, got {self.rest_s!r}")
        if self.segment_s < 20 * self.sample_time_s or self.probe_s <= self.step_at_s + 10 * self.sample_time_s:
            raise ValueError("segment_s must hold 20 samples, and probe_s must end well after step_at_s")

    @property
    def setpoint_v(self) -> float:
        return self.setpoint_rpm / RPM_PER_VOLT

    @property
    def band_fraction(self) -> float:
        return self.band_percent / 100.0

    def profile(self):
        """The closed-loop profile: set-point, 2 × set-point, set-point, ``segment_s`` each."""
        from servotune.kernel.scenarios import Scenario

        sp, d = self.setpoint_rpm, self.segment_s
        return Scenario("autotune", 3 * d, ((0.0, sp), (d, 2 * sp), (2 * d, sp)))

    def limits(self):
        """The runs' :class:`servotune.runtime.safety.SafetyLimits`."""
        from servotune.runtime.safety import SafetyLimits

        return SafetyLimits(-self.u_limit_v, self.u_limit_v, self.slew_v_per_s,
                            max_consecutive_late=self.max_consecutive_late)


# ---------------------------------------------------------------------------------------------
# Model sets


@dataclass(frozen=True)
class ModelBox:
    """An axis-aligned box of FOPDT models (K, T [s], L [s] intervals) around a centre model."""

    centre: FopdtModel
    intervals: dict  # "K"/"T"/"L" -> (low, high)

    def models(self) -> list[FopdtModel]:
        """The centre and the eight corners (duplicates removed, T > 0 and L >= 0 kept)."""
        out = [self.centre]
        lows_highs = [self.intervals[p] for p in PARAMETERS]
        for k, t, lag in itertools.product(*lows_highs):
            m = FopdtModel(float(k), max(float(t), 1e-6), max(float(lag), 0.0))
            if m not in out:
                out.append(m)
        return out

    def contains(self, model: FopdtModel) -> bool:
        values = dict(zip(PARAMETERS, (model.gain, model.time_constant_s, model.dead_time_s)))
        return all(lo <= values[p] <= hi for p, (lo, hi) in self.intervals.items())

    def relative_width(self) -> dict:
        """Half-width / centre of each parameter."""
        c = dict(zip(PARAMETERS, (self.centre.gain, self.centre.time_constant_s, self.centre.dead_time_s)))
        return {p: (hi - lo) / 2.0 / abs(c[p]) if c[p] else math.inf for p, (lo, hi) in self.intervals.items()}

    def to_dict(self) -> dict:
        return {"centre": self.centre.to_dict(), "intervals": {p: list(v) for p, v in self.intervals.items()}}


# A closed-loop residual this much wider than white noise (servotune.sysid.ripple.structure_factor)
# says the model misses part of the plant; below it (an FOPDT plant gives 1.0) nothing changes.
STRUCTURE_FACTOR_MIN = 1.2


def _structure_widened(ci95: dict, model: FopdtModel, residual_v, r_v, sample_time_s: float) -> dict:
    """The closed-loop intervals widened by the residual's structure factor when it is clear.

    The intervals treat the residual as the noise the loop passes on; a model that misses part of
    the plant leaves more than that, and the box must not be narrowed below it.
    """
    from servotune.sysid.ripple import structure_factor

    factor = structure_factor(r_v, residual_v, sample_time_s)
    if factor <= STRUCTURE_FACTOR_MIN:
        return ci95
    centre = {"K": model.gain, "T": model.time_constant_s, "L": model.dead_time_s}
    return {k: (centre[k] - factor * (centre[k] - lo), centre[k] + factor * (hi - centre[k]))
            for k, (lo, hi) in ci95.items()}


def widened_box(centre: FopdtModel, ci95: dict, margin: tuple) -> ModelBox:
    """The 95 % intervals ``ci95`` widened by ``margin`` × the centre value on each side.

    A parameter without an interval gets centre ± margin × centre. T stays > 0 and L >= 0.
    """
    values = dict(zip(PARAMETERS, (centre.gain, centre.time_constant_s, centre.dead_time_s)))
    out = {}
    for p, m in zip(PARAMETERS, margin):
        c = values[p]
        lo, hi = ci95.get(p, (c, c)) if ci95 else (c, c)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo = hi = c
        lo, hi = min(lo, c) - m * abs(c), max(hi, c) + m * abs(c)
        if p == "T":
            lo = max(lo, 1e-3 * c)
        if p == "L":
            lo = max(lo, 0.0)
        out[p] = (float(lo), float(hi))
    return ModelBox(centre, out)


def narrowed_box(previous: ModelBox, new: ModelBox) -> tuple[ModelBox, bool]:
    """The intersection of two boxes, centred on ``new``'s centre; (box, True) if they overlap.

    Without overlap in some parameter the plant has moved outside what was known: the new box
    alone is returned, with False.
    """
    out = {}
    for p in PARAMETERS:
        lo = max(previous.intervals[p][0], new.intervals[p][0])
        hi = min(previous.intervals[p][1], new.intervals[p][1])
        if lo > hi:
            return new, False
        out[p] = (lo, hi)
    values = dict(zip(PARAMETERS, (new.centre.gain, new.centre.time_constant_s, new.centre.dead_time_s)))
    clipped = [min(max(values[p], out[p][0]), out[p][1]) for p in PARAMETERS]
    return ModelBox(FopdtModel(clipped[0], clipped[1], clipped[2]), out), True


# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Design:
    """A designed controller: the controller, its file object and how it was obtained."""

    controller: Any
    data: dict
    stage: str  # "robust", "nominal" or "robust (nominal not verified)"
    model: FopdtModel
    box: ModelBox
    predicted: dict  # worst simulated overshoot / settling ratio over the box's models, and 'ok'
    time_s: float


@dataclass(frozen=True)
class Iteration:
    """One closed-loop run, what it measured and what was identified from it."""

    index: int
    design: Design
    log: str
    ended: str
    reason: str
    fit_model: FopdtModel | None
    fit_ci95: dict
    segments: tuple  # SegmentMetrics.to_dict() against the limit of fit_model (or the design model)
    settling_ratio: float  # worst over the set-point steps (inf: a step did not settle)
    step_ratio: float | None  # the first (set-point) step's ratio
    overshoot_percent: float  # worst over the set-point steps
    outcome: str
    times_s: dict
    signals: tuple = field(default=(), repr=False, compare=False)  # (t, r, y, u) of the control rows
    mean_ratio: float = math.inf  # mean over the set-point steps: what is compared from run to run
    # The metrics above are noise-separated (run_metrics with the fit's output) when the closed-loop
    # fit worked; these are the logged output's as it is, and the residual's noise level [RPM].
    raw_settling_ratio: float = math.inf
    raw_overshoot_percent: float = math.nan
    noise_rpm: float | None = None
    fitted_y: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"index": self.index, "stage": self.design.stage, "design_model": self.design.model.to_dict(),
                "box": self.design.box.to_dict(), "predicted": dict(self.design.predicted),
                "design_time_s": self.design.time_s, "log": self.log, "ended": self.ended, "reason": self.reason,
                "closed_loop_model": None if self.fit_model is None else self.fit_model.to_dict(),
                "closed_loop_ci95": {k: list(v) for k, v in self.fit_ci95.items()},
                "segments": list(self.segments), "settling_ratio": _finite(self.settling_ratio),
                "step_ratio": self.step_ratio, "mean_ratio": _finite(self.mean_ratio),
                "overshoot_percent": self.overshoot_percent,
                "raw_settling_ratio": _finite(self.raw_settling_ratio),
                "raw_overshoot_percent": _finite(self.raw_overshoot_percent), "noise_rpm": self.noise_rpm,
                "outcome": self.outcome, "times_s": dict(self.times_s)}


@dataclass(frozen=True)
class AutotuneResult:
    """Everything the autotune did: the open-loop model, every iteration, the final controller.

    ``final_index`` is the iteration whose controller is the final one (None if no controller
    ran safely); ``final_data`` its controller-file object. ``signal_number`` is set when a run
    or a design was stopped by a signal (SIGINT/SIGTERM; the autotune stopped there). ``times_s``
    holds the wall time of each stage.
    """

    settings: AutotuneSettings
    probe_model: FopdtModel
    step_identification: dict
    iterations: tuple
    final_index: int | None
    final_data: dict | None
    stopped: str
    signal_number: int | None
    times_s: dict
    files: tuple
    # Every rig step as it ended (``rig_step_record``), and the last value the card accepted when a
    # final 0 V write failed (None: every rig step ended at 0 V).
    rig_steps: tuple = ()
    output_may_be_v: float | None = None

    def to_dict(self) -> dict:
        s = self.settings
        return {"schema": AUTOTUNE_SCHEMA, "rig_steps": [dict(r) for r in self.rig_steps],
                "output_may_be_v": self.output_may_be_v,
                "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.__dict__.items()},
                "probe_model": self.probe_model.to_dict(), "step_identification": self.step_identification,
                "iterations": [it.to_dict() for it in self.iterations], "final_iteration": self.final_index,
                "stopped": self.stopped, "signal_number": self.signal_number, "times_s": dict(self.times_s),
                "files": list(self.files)}


class RigStepFailed(Exception):
    """An open-loop rig step (probe or step experiment) did not end normally, or its final 0 V write failed.

    ``steps`` holds the ``rig_step_record`` of every rig step run so far (this one last);
    ``output_may_be_v`` the last value the card accepted when the final 0 V write failed (None
    when the output was set to 0 V).
    """

    def __init__(self, what: str, result: Any, steps: Sequence = ()) -> None:
        self.what, self.result, self.steps = what, result, tuple(steps)
        self.output_may_be_v = None if result.safe_stop_ok else float(result.u_v[-1])
        if result.ended == "completed" and not result.safe_stop_ok:
            super().__init__(f"the {what}'s final 0 V write failed: {result.reason}")
        else:
            super().__init__(f"the {what} ended early: {result.reason}")


def rig_step_record(step: str, log: str, result: Any) -> dict:
    """What ``autotune.json`` and ``report.md`` record of one rig step: how it ended and its final write.

    Parameters
    ----------
    step : str
        Its name (``probe``, ``step experiment``, ``run 1`` …).
    log : str
        Its log file (in the output folder).
    result : servotune.runtime.loop.RunResult
        The run.

    Returns
    -------
    dict
        ``step``, ``log``, ``ended``, ``reason``, ``safe_stop_ok``, ``final_write_v`` (0.0 only
        when the 0 V write succeeded, else None) and ``output_may_be_v`` (the last value the card
        accepted when it failed, else None).
    """
    ok = bool(result.safe_stop_ok)
    return {"step": step, "log": log, "ended": result.ended, "reason": result.reason, "safe_stop_ok": ok,
            "final_write_v": float(result.u_v[-1]) if ok else None,
            "output_may_be_v": None if ok else float(result.u_v[-1])}


def check_rig_step(step: str, log: str, result: Any, steps: list) -> bool:
    """Record a rig step in ``steps``; whether its final 0 V write succeeded (the next step may run).

    Parameters
    ----------
    step, log : str
        As for :func:`rig_step_record`.
    result : servotune.runtime.loop.RunResult
        The run.
    steps : list
        The records so far; this one is appended.

    Returns
    -------
    bool
        False if the output may still be driven: the autotune must stop before any rest or
        further step (a rest that is not at 0 V would start the next record from a moving motor).
    """
    steps.append(rig_step_record(step, log, result))
    return bool(result.safe_stop_ok)


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _signal_number(result: Any) -> int | None:
    if getattr(result, "ended", None) != "signal":
        return None
    import signal

    for sig in signal.Signals:
        if sig.name in str(result.reason).split():
            return int(sig)
    return int(signal.SIGINT)


# ---------------------------------------------------------------------------------------------
# Designs


Designer = Callable[[FopdtModel, ModelBox, bool, AutotuneSettings, Progress], tuple]


def design_pidnn(model: FopdtModel, box: ModelBox, robust: bool, settings: AutotuneSettings,
                 progress: Progress = None) -> tuple:
    """The default designer: optimised PIDNN weights; robust over ``box.models()``, else nominal.

    Returns
    -------
    (controller, data) : PidnnController, dict
        The controller and its controller-file object (``servotune design``'s schema).
    """
    from servotune.design.metrics import simulated_metrics
    from servotune.design.optimise import optimise_pidnn
    from servotune.design.search import SearchSettings
    from servotune.kernel.controller_file import controller_to_dict

    u = settings.u_limit_v
    env = default_envelope(box.models() if robust else [model], u) if settings.envelope else None
    beta = TRACKING_GAIN if env is not None else 0.0
    if robust:
        tighten = settings.robust_tighten_steps
        search = SearchSettings(candidates=settings.robust_candidates,  # None: the search's default
                                tighten_steps=SearchSettings.tighten_steps if tighten is None else tighten)
        result = optimise_pidnn(model, settings.sample_time_s, -u, u, robust=True, model_set=box.models(),
                                progress=progress, settings=search, envelope=env, tracking_gain=beta)
    else:
        search = SearchSettings(candidates=settings.nominal_candidates)
        result = optimise_pidnn(model, settings.sample_time_s, -u, u, progress=progress, settings=search,
                                envelope=env, tracking_gain=beta)
    ctrl = result.controller
    extra = {} if env is None else {"envelope": env.to_dict()}
    data = controller_to_dict(ctrl, "pidnn-opt", model, "parallel", optimisation=result.to_dict(),
                              metrics=simulated_metrics(ctrl, model, u_min_v=-u, u_max_v=u), **extra)
    return ctrl, data


def predicted_metrics(controller: Any, box: ModelBox, settings: AutotuneSettings) -> dict:
    """Simulate the profile on every model of ``box``; the worst overshoot [%] and settling ratio.

    ``ok`` (the design is *verified*) holds the robust design's contract on the run's profile:
    every set-point step of every model settles, the first step (the design's event) stays within
    the overshoot ceiling on every model, and the whole profile does on the centre. The worst
    overshoot of the other steps over the corners is reported, not required (the robust search
    optimises only the design step on the corners).
    """
    from servotune.design.metrics import segment_metrics
    from servotune.kernel.simulate import simulate_closed_loop

    models = box.models()
    scenario = settings.profile()
    u = settings.u_limit_v
    resp = simulate_closed_loop(controller, models, scenario, u_min_v=-u, u_max_v=u)
    y, uu = np.atleast_2d(resp.y_v), np.atleast_2d(resp.u_v)
    worst_os = worst_ratio = first_os = centre_os = 0.0
    for i, m in enumerate(models):
        steps = [s for s in segment_metrics(resp.t_s, resp.r_v, y[i], uu[i], scenario, m, -u, u,
                                            settings.band_fraction) if s.kind == "setpoint"]
        for j, s in enumerate(steps):
            os_ = s.overshoot_percent or 0.0
            worst_os = max(worst_os, os_)
            worst_ratio = max(worst_ratio, math.inf if s.settling_ratio is None else s.settling_ratio)
            if j == 0:
                first_os = max(first_os, os_)
            if i == 0:
                centre_os = max(centre_os, os_)
    ceiling = settings.overshoot_ceiling_percent
    ok = first_os <= ceiling and centre_os <= ceiling and math.isfinite(worst_ratio)
    out: dict[str, Any] = {"models": len(models), "worst_overshoot_percent": worst_os,
                           "first_step_overshoot_percent": first_os, "centre_overshoot_percent": centre_os,
                           "worst_settling_ratio": _finite(worst_ratio), "ok": bool(ok)}
    if settings.envelope:
        # The whole envelope on the box's centre at the nominal targets: what the written
        # controller promises beyond the run's own profile (reported; the profile decides ok).
        check = check_envelope(controller, box.centre, default_envelope(models, u))
        out["envelope"] = {"ok": check.ok, **check.worst()}
    return out


def _interrupt_signal(exc: KeyboardInterrupt) -> int:
    """The signal behind a KeyboardInterrupt: SIGTERM, SIGHUP, SIGQUIT (``servotune.interrupts``) or SIGINT."""
    from servotune.interrupts import interrupt_signal

    return interrupt_signal(exc)


def _design(designer: Designer, model: FopdtModel, box: ModelBox, robust: bool, settings: AutotuneSettings,
            progress: Progress, stage: str) -> Design:
    import signal

    from servotune.interrupts import Terminated, received_signal

    t0 = time.perf_counter()
    try:
        ctrl, data = designer(model, box, robust, settings, progress)
        predicted = predicted_metrics(ctrl, box, settings)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        # A stop signal that lands inside a C extension (scipy's LP, CasADi, their first import)
        # can surface as another exception; it is still the signal that stopped the design.
        signum = received_signal()
        if signum is None:
            raise
        raise (KeyboardInterrupt() if signum == int(signal.SIGINT)
               else Terminated(signal.Signals(signum).name, signum)) from exc
    data = {**data, "autotune": {"stage": stage, "box": box.to_dict(), "predicted": predicted}}
    return Design(ctrl, data, stage, model, box, predicted, time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------
# Rig steps


def _rest(backend: Any, settings: AutotuneSettings, sleep: Callable[[float], None]) -> None:
    if getattr(backend, "name", "") != "sim" and settings.rest_s > 0:
        sleep(settings.rest_s)  # the output is at 0 V: let the motor stop, so the record starts from rest


def _open_loop(backend_factory, index: int, to_v: float, at_s: float, duration_s: float,
               settings: AutotuneSettings, log_path: Path, sleep, model: FopdtModel | None = None):
    from servotune.runtime.experiment import StepExperiment, run_step_experiment

    backend = backend_factory(index)
    _rest(backend, settings, sleep)
    experiment = StepExperiment(0.0, float(to_v), at_s, duration_s, settings.sample_time_s)
    realtime = getattr(backend, "name", "") != "sim"
    return run_step_experiment(experiment, backend, log_path, realtime, settings.limits(),
                               model=model if settings.follow_check else None)


def _identify_record(result, dead_time_max_s: float | None = None):
    from servotune.sysid.identify import identify

    rows = result.control_rows()
    return identify(result.t_s[rows], result.u_v[rows], result.y_v[rows], initial_state="settled",
                    check_second_lag=False, dead_time_max_s=dead_time_max_s)


def _closed_loop_run(backend_factory, index: int, controller: Any, settings: AutotuneSettings,
                     log_path: Path, sleep, model: FopdtModel | None = None):
    from servotune.runtime.loop import LoopSettings, run

    backend = backend_factory(index)
    _rest(backend, settings, sleep)
    reference = settings.profile().reference_v(settings.sample_time_s)
    realtime = getattr(backend, "name", "") != "sim"
    return run(controller, backend, reference, LoopSettings(settings.sample_time_s, realtime), settings.limits(),
               log_path, model=model if settings.follow_check else None)


@dataclass(frozen=True)
class RunMetrics:
    """A profile run's metrics against one plant's physical limit.

    With the closed-loop fit's simulated output (``fitted_y``), the settling and overshoot are the
    *noise-separated* ones of :func:`run_metrics`; ``raw_*`` are always those of the logged
    output as it is.

    Attributes
    ----------
    segments : tuple of dict
        ``SegmentMetrics.to_dict()`` of every segment of the logged output.
    worst_ratio : float
        Worst settling ratio (settling time / limit) over the set-point steps; inf if one did
        not settle.
    first_ratio : float or None
        The first step's ratio (the design's event).
    mean_ratio : float
        Mean ratio over the set-point steps (inf if one did not settle): what the autotune
        compares from run to run, less sensitive to one noisy band exit than the worst.
    overshoot_percent : float
        Worst overshoot over the set-point steps [%].
    raw_worst_ratio, raw_overshoot_percent : float
        The same of the logged output as it is (noise included).
    noise_rpm : float or None
        The noise level the separation used: a robust (MAD) standard deviation of the fit's
        residual [RPM]; None without a fit.
    """

    segments: tuple
    worst_ratio: float
    first_ratio: float | None
    mean_ratio: float
    overshoot_percent: float
    raw_worst_ratio: float = math.inf
    raw_overshoot_percent: float = math.nan
    noise_rpm: float | None = None


# A logged excursion counts as the response's, not the noise's, only beyond this many residual
# standard deviations: a Gaussian sample passes 4.5 σ with probability 7e-6, so a 15 s run at
# 10 ms (1 500 samples) shows a spurious one about once in a hundred runs.
NOISE_SIGMAS = 4.5


def run_metrics(signals: tuple, model: FopdtModel, settings: AutotuneSettings,
                fitted_y: np.ndarray | None = None) -> RunMetrics:
    """A profile run's metrics against the physical limit (:mod:`servotune.design.bounds`) of ``model``.

    Without ``fitted_y`` the metrics are those of the logged output. With it (the closed-loop
    fit's simulated output: the known controller and the identified model driven by the logged
    set-point alone, so without the run's noise) each set-point step's metrics are separated
    from the sensor noise, and never below what the log itself shows beyond the noise:

    * overshoot = max(the fitted output's, the logged one − NOISE_SIGMAS·σ), σ the residual's
      robust standard deviation;
    * settling time = max(the fitted output's, the logged output's in the band widened by
      NOISE_SIGMAS·σ): a sample outside that wider band is the response's, not the noise's.

    A tacho noise of 1 RPM peaks at about 3.3 RPM over a 5 s segment, 1.6 % of a 200 RPM step:
    the raw peak alone would fail a 1 % overshoot ceiling with a loop that does not overshoot at
    all. Where the model misses part of the response, the second term of each line keeps it.

    Parameters
    ----------
    signals : tuple of numpy.ndarray
        (t [s], r [V], y [V], u [V]) of the control rows (``Iteration.signals``).
    model : FopdtModel
        The plant whose limit the settling times are compared with.
    settings : AutotuneSettings
        The profile, band and clamp.
    fitted_y : numpy.ndarray, optional
        The closed-loop fit's output at the samples of ``signals`` [V].

    Returns
    -------
    RunMetrics
    """
    from servotune.design.metrics import segment_metrics

    t, r, y, u = signals
    lim = settings.u_limit_v
    profile = settings.profile()
    segs = segment_metrics(t, r, y, u, profile, model, -lim, lim, settings.band_fraction)
    steps = [s for s in segs if s.kind == "setpoint"]
    raw = [math.inf if s.settling_ratio is None else s.settling_ratio for s in steps]
    raw_os = max((s.overshoot_percent or 0.0) for s in steps)
    if fitted_y is None:
        return RunMetrics(tuple(s.to_dict() for s in segs), max(raw), steps[0].settling_ratio,
                          float(np.mean(raw)), raw_os, max(raw), raw_os, None)
    fitted_y = np.asarray(fitted_y, dtype=float)
    # The noise is what is left of the residual without the tacho's ripple (a periodic component,
    # servotune.sysid.ripple): read as noise it would inflate σ and hide an overshoot in the allowance.
    from servotune.sysid.ripple import without_ripple

    residual = without_ripple(r, y - fitted_y, float(np.median(np.diff(t))))
    sigma_v = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
    allowance_v = NOISE_SIGMAS * sigma_v
    fitted = [s for s in segment_metrics(t, r, fitted_y, u, profile, model, -lim, lim, settings.band_fraction)
              if s.kind == "setpoint"]
    ratios, overshoots = [], []
    widened: dict = {}  # band fraction -> the logged output's set-point steps in that band
    for j, (s_raw, s_fit) in enumerate(zip(steps, fitted, strict=True)):
        step_v = abs(s_raw.to_rpm - s_raw.from_rpm) / RPM_PER_VOLT
        wide = min(settings.band_fraction + allowance_v / step_v, 0.5)
        if wide not in widened:
            widened[wide] = [s for s in segment_metrics(t, r, y, u, profile, model, -lim, lim, wide)
                             if s.kind == "setpoint"]
        s_wide = widened[wide][j]
        overshoots.append(max(s_fit.overshoot_percent or 0.0,
                              (s_raw.overshoot_percent or 0.0) - 100.0 * allowance_v / step_v, 0.0))
        t_fit, t_wide, bound = s_fit.settling_time_s, s_wide.settling_time_s, s_fit.bound_settling_time_s
        ratios.append(math.inf if t_fit is None or t_wide is None or not bound else max(t_fit, t_wide) / bound)
    return RunMetrics(tuple(s.to_dict() for s in segs), max(ratios), ratios[0], float(np.mean(ratios)),
                      max(overshoots), max(raw), raw_os, sigma_v * RPM_PER_VOLT)


# ---------------------------------------------------------------------------------------------
# The autotune


def autotune(backend_factory: Callable[[int], Any], settings: AutotuneSettings, out_dir,
             designer: Designer | None = None, progress: Progress = None,
             sleep: Callable[[float], None] = time.sleep, rig_steps: list | None = None) -> AutotuneResult:
    """Tune a PIDNN on the plant behind ``backend_factory`` (see the module docstring).

    Parameters
    ----------
    backend_factory : callable
        ``backend_factory(i)`` returns a fresh, unopened backend (``servotune.runtime.backends``) for the
        i-th rig step (0 the probe, 1 the step experiment, 2… the closed-loop runs).
    settings : AutotuneSettings
    out_dir : path-like
        An existing folder; every log and the per-iteration controller and model files go there.
    designer : callable, optional
        ``designer(model, box, robust, settings, progress) -> (controller, data)``; default
        :func:`design_pidnn`.
    progress : callable, optional
        Receives one-line progress messages.
    sleep : callable
        How to wait ``settings.rest_s`` at 0 V before each rig step (not on the sim backend).
    rig_steps : list, optional
        Receives the ``rig_step_record`` of each rig step as it ends (the caller still has them
        when an interrupt or an error ends the autotune between steps).

    Returns
    -------
    AutotuneResult

    Raises
    ------
    RigStepFailed
        The probe or the step experiment ended early (a fault or a signal), or its final 0 V
        write failed: nothing was designed.
    servotune.kernel.errors.InputError
        The records give no usable model, or the set-point cannot be held within the clamp.
    """
    from servotune.kernel.controller_file import write_controller_file
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import write_model_file
    from servotune.runtime.safety import check_setpoints_holdable
    from servotune.sysid.closed_loop import fit_closed_loop

    designer = designer or design_pidnn
    say = progress or (lambda text: None)
    out = Path(out_dir)
    files: list[str] = []
    times: dict[str, float] = {}
    rig_steps = [] if rig_steps is None else rig_steps
    output_may_be_v = None
    ts = settings.sample_time_s
    sp_v = settings.setpoint_v
    if 2 * sp_v >= 10.0:
        raise InputError(f"the profile's 2 × {settings.setpoint_rpm:g} RPM reaches the tacho's 10 V (2000 RPM) "
                         "full scale")

    # 1. Probe: half the set-point's voltage (the gain is unknown), then the step experiment.
    t0 = time.perf_counter()
    probe_v = min(0.5 * sp_v, 0.5 * settings.u_limit_v)
    say(f"probe: 0 -> {probe_v:.3g} V for {settings.probe_s:g} s")
    probe = _open_loop(backend_factory, 0, probe_v, settings.step_at_s, settings.probe_s, settings,
                       out / "probe.csv", sleep)
    files.append("probe.csv")
    if not check_rig_step("probe", "probe.csv", probe, rig_steps) or probe.ended != "completed":
        raise RigStepFailed("probe", probe, rig_steps)
    probe_model = _identify_record(probe).model
    if probe_model.gain <= 0:
        raise InputError(f"the probe gives K = {probe_model.gain:.4g} <= 0: check the wiring (a reverse-acting "
                         "plant is not autotuned)")
    u_hold = sp_v / probe_model.gain
    if abs(u_hold) > 0.95 * settings.u_limit_v:
        raise InputError(f"holding {settings.setpoint_rpm:g} RPM needs about {u_hold:.3g} V (probe K = "
                         f"{probe_model.gain:.3g}), beyond the clamp ±{settings.u_limit_v:g} V")
    settle_s = probe_model.time_constant_s + probe_model.dead_time_s
    step_s = settings.step_at_s + max(2.0, 10.0 * settle_s)
    say(f"probe model K {probe_model.gain:.4g}, T {probe_model.time_constant_s:.4g} s, "
        f"L {probe_model.dead_time_s:.4g} s; step experiment 0 -> {u_hold:.3g} V for {step_s:.3g} s")
    step = _open_loop(backend_factory, 1, u_hold, settings.step_at_s, step_s, settings, out / "step.csv", sleep,
                      probe_model)
    files.append("step.csv")
    if not check_rig_step("step experiment", "step.csv", step, rig_steps) or step.ended != "completed":
        raise RigStepFailed("step experiment", step, rig_steps)
    ident = _identify_record(step, dead_time_max_s=max(0.3 * step_s, 5 * ts))
    write_model_file(out / "model_step.json", ident.to_dict())
    files.append("model_step.json")
    model = ident.model
    times["experiments_s"] = time.perf_counter() - t0
    say(f"identified K {model.gain:.4g}, T {model.time_constant_s:.4g} s, L {model.dead_time_s:.4g} s")
    try:
        check_setpoints_holdable(settings.profile().reference_v(ts), model.gain, -settings.u_limit_v,
                                 settings.u_limit_v)
    except ValueError as exc:
        raise InputError(f"the identified plant: {exc}") from None

    # 2. Robust design over the widened intervals, verified in simulation.
    box = widened_box(model, ident.ci95, settings.first_margin)
    say("robust design over " + ", ".join(f"{p} [{lo:.4g}, {hi:.4g}]" for p, (lo, hi) in box.intervals.items()))
    iterations: list[Iteration] = []
    best: Iteration | None = None
    stopped, signum = "", None
    try:  # nothing is driven while a design runs: an interrupt ends the tuning with what was done
        current = _design(designer, model, box, True, settings, progress, "robust")
        times["design_1_s"] = current.time_s
        if not current.predicted["ok"]:
            stopped = "the first design failed its verification in simulation"
    except KeyboardInterrupt as exc:
        signum, stopped = _interrupt_signal(exc), "interrupted during the first design"
    # 3-4. Closed-loop runs, re-identification, narrowing, redesign.
    for i in range(1, settings.max_iterations + 1):
        if stopped:
            break
        name = f"iter{i}"
        write_controller_file(out / f"{name}_controller.json", current.data)
        files.append(f"{name}_controller.json")
        say(f"closed-loop run {i} ({current.stage} design)")
        t_run = time.perf_counter()
        result = _closed_loop_run(backend_factory, 1 + i, current.controller, settings, out / f"{name}_run.csv",
                                  sleep, current.model)
        files.append(f"{name}_run.csv")
        stage_times = {"run_s": time.perf_counter() - t_run, "design_s": current.time_s}
        rows = result.control_rows()
        signals = (result.t_s[rows], result.r_v[rows], result.y_v[rows], result.u_v[rows])
        if not check_rig_step(f"run {i}", f"{name}_run.csv", result, rig_steps):
            # Not judged, not accepted: nothing more may run while the output may be driven.
            output_may_be_v = float(result.u_v[-1])
            signum = _signal_number(result)
            outcome = (f"the final 0 V write failed: the output may still be driven at {output_may_be_v:g} V"
                       + (": rolled back" if best else ""))
            iterations.append(Iteration(i, current, f"{name}_run.csv", result.ended, result.reason, None, {}, (),
                                        math.inf, None, math.nan, outcome, stage_times, signals))
            stopped = f"run {i}: {outcome}"
            break
        if result.ended != "completed":
            signum = _signal_number(result)
            outcome = ("stopped by a signal" if signum else f"failed ({result.ended})") + (
                ": rolled back" if best else "")
            iterations.append(Iteration(i, current, f"{name}_run.csv", result.ended, result.reason, None, {}, (),
                                        math.inf, None, math.nan, outcome, stage_times, signals))
            stopped = f"run {i}: {result.reason}"
            break
        t_fit = time.perf_counter()
        try:
            fit = fit_closed_loop(*signals[:3], current.controller, u_v=signals[3], start=current.model,
                                  noise_draws=settings.closed_loop_noise_draws)
            fit_model = fit.model
            fit_ci = {k: (float(lo), float(hi)) for k, (lo, hi) in fit.ci95.items()}
            fit_ci = _structure_widened(fit_ci, fit.model, fit.residual_v, signals[1], settings.sample_time_s)
            if not (fit_model.gain > 0 and all(math.isfinite(v) for iv in fit_ci.values() for v in iv)):
                raise ValueError("no finite intervals")
        except ValueError as exc:
            fit_model, fit_ci = None, {}
            say(f"closed-loop identification of run {i} failed ({exc}); the design model is kept")
        fitted_y = None if fit_model is None else fit.fitted_v
        stage_times["identify_s"] = time.perf_counter() - t_fit
        if fit_model is not None:
            write_model_file(out / f"{name}_model.json",
                             {**fit_model.to_dict(), "ci95": {k: list(v) for k, v in fit_ci.items()},
                              "method": "closed-loop indirect output-error (servotune.sysid.closed_loop)",
                              "fit_percent": fit.fit_percent, "source": {"file": f"{name}_run.csv"}})
            files.append(f"{name}_model.json")
        limit_model = fit_model or current.model
        measured = run_metrics(signals, limit_model, settings, fitted_y)
        overshoot = measured.overshoot_percent
        # The ceiling is a safety limit: held on the logged peak as it is, noise included.
        unsafe_os = measured.raw_overshoot_percent > settings.overshoot_ceiling_percent
        if unsafe_os or not math.isfinite(measured.worst_ratio):
            outcome = ("unsafe: overshoot above the ceiling" if unsafe_os
                       else "unsafe: a step did not settle") + (": rolled back" if best else "")
            stopped = f"run {i}: {outcome}"
        elif best is not None and measured.mean_ratio >= (1.0 - settings.improvement) * run_metrics(
                best.signals, limit_model, settings, best.fitted_y).mean_ratio:
            outcome = "no improvement: kept the previous controller"
            stopped = f"run {i}: no improvement"
        else:
            outcome = "accepted"
        it = Iteration(i, current, f"{name}_run.csv", result.ended, result.reason, fit_model, fit_ci,
                       measured.segments, measured.worst_ratio, measured.first_ratio, overshoot, outcome,
                       stage_times, signals, measured.mean_ratio, measured.raw_worst_ratio,
                       measured.raw_overshoot_percent, measured.noise_rpm, fitted_y)
        iterations.append(it)
        if outcome == "accepted":
            best = it
        say(f"run {i}: settling ratio mean {measured.mean_ratio:.3g}, worst {measured.worst_ratio:.3g}, overshoot "
            f"{overshoot:.3g} % (logged as is: worst ratio {measured.raw_worst_ratio:.3g}, overshoot "
            f"{measured.raw_overshoot_percent:.3g} %): {outcome}")
        if stopped or i == settings.max_iterations:
            stopped = stopped or f"{settings.max_iterations} closed-loop runs (the most)"
            break
        if fit_model is None:
            stopped = f"run {i}: no closed-loop model to narrow the set with"
            break
        box, overlap = narrowed_box(box, widened_box(fit_model, fit_ci, settings.narrow_margin))
        if not overlap:
            say("the closed-loop intervals do not overlap the previous set: the plant changed; the new set alone")
        try:
            candidate = _design(designer, box.centre, box, False, settings, progress, "nominal")
            if not candidate.predicted["ok"]:
                say("the nominal redesign fails its verification on the narrowed set: robust design over it")
                robust = _design(designer, box.centre, box, True, settings, progress,
                                 "robust (nominal not verified)")
                candidate = replace(robust, time_s=robust.time_s + candidate.time_s)
        except KeyboardInterrupt as exc:
            signum, stopped = _interrupt_signal(exc), f"interrupted during redesign {i + 1}"
            break
        times[f"design_{i + 1}_s"] = candidate.time_s
        if not candidate.predicted["ok"]:
            stopped = f"redesign {i + 1} failed its verification in simulation"
            break
        current = candidate
    times["total_s"] = time.perf_counter() - t0
    final_data = None
    if best is not None:
        final_data = {**best.design.data, "autotune": {**best.design.data["autotune"], "iteration": best.index,
                                                       "measured_settling_ratio": _finite(best.settling_ratio),
                                                       "measured_mean_ratio": _finite(best.mean_ratio),
                                                       "measured_overshoot_percent": best.overshoot_percent}}
        write_controller_file(out / "controller.json", final_data)
        files.append("controller.json")
    return AutotuneResult(settings, probe_model, ident.to_dict(), tuple(iterations),
                          None if best is None else best.index, final_data, stopped, signum, times, tuple(files),
                          tuple(rig_steps), output_may_be_v)
