"""Autotune: probe → step experiment → identify → robust design → verified closed-loop runs that narrow the model.

The application layer above ``sysid``, ``design`` and ``runtime``: it sees the plant only through
the logs of the runs it makes (a simulated plant's truth stays inside its backend).

:func:`autotune` is a short function of named steps with typed values between them (issue 23).
Each rig step runs through :func:`servotune.runtime.loop.run`, the safe run path of ``servotune
run``: the loop's safety guard, 0 V at the end of every run, SIGINT, SIGTERM, SIGHUP and SIGQUIT
end the run at 0 V and the autotune with it. Every rig step's final 0 V write is checked
(:func:`check_rig_step`): if it failed, the output may still be driven, nothing more is run (no
rest, no experiment that would start from a motor that is not at rest) and the result says so
(``AutotuneResult.output_may_be_v``, or ``RigStepFailed`` for the open-loop steps).

1. *probe* (:func:`probe_step` → :class:`Probe`): a short open-loop step from rest to half the
   set-point's voltage, at least ``PROBE_MIN_V`` (enough to break away from static friction),
   identified roughly.
2. *step* (:func:`plan_step` → :class:`StepPlan`, :func:`step_experiment`): at the operating point,
   between two moving levels (``AutotuneSettings.moving_step``, the default): the input of the
   set-point (or of the probe's speed, if faster) held until settled, then ``MOVING_STEPS`` steps
   between it and twice it. A dead band or a drive offset then shows as an output offset, not as
   a low K (a step from rest of the issue's motor gives K 10-25 % low).
3. *identify* (:func:`identify_step` → :class:`StepModel`): the output-error FOPDT of the record
   from shortly before the first step (:func:`servotune.sysid.identify.identify`), with its 95 %
   intervals, and the P2D test of a second lag on the same record
   (:func:`servotune.sysid.p2d.fit_p2d`): when significant, the P2D is the *structure model*.
4. *design* and *verify* (:func:`first_design`): the robust PIDNN over the intervals widened by
   ``first_margin`` (box centre and 8 corners, :func:`servotune.design.optimise.optimise_pidnn`),
   verified by simulating the run's profile on those nine models (:func:`predicted_metrics`): every
   step settles, the first step within the overshoot ceiling on every model and the whole profile
   on the centre; with a structure model, also every step on it within
   ``structure_overshoot_percent`` (over the envelope too), and the reported prediction is the
   structure model's.
5. *run* (:func:`run_step`): the verified controller over the profile (set-point, 2 × set-point,
   set-point), logged; *re-identify* (:func:`reidentify`): the indirect closed-loop fit of
   :func:`servotune.sysid.closed_loop.fit_closed_loop` (the known controller simulated in the loop
   with the candidate model from the recorded set-point alone, fitting y and u, with an input offset
   for a dead band), its intervals widened by the residual's structure factor; *judge*
   (:func:`judge`): the settling and overshoot separated from the sensor noise by that fit
   (:func:`run_metrics`, the noise σ with the tacho's ripple removed), the overshoot ceiling held on
   the raw peak.
6. *narrow* (:func:`narrow`): the box intersected with the new intervals widened by
   ``narrow_margin`` (if they do not overlap, the plant has changed: the new box alone), but never
   below the structure error: where the step experiment and the closed loop disagree beyond their
   intervals, the box keeps both (:func:`keep_structure_error`), and with a structure model it is
   recentred on the FOPDT that puts the second lag into the dead time (:func:`structure_centred`).
   *redesign* (:func:`redesign`): the nominal design for the box's centre, verified on the box's nine
   models; if that fails, the robust design over the box. Steps 5-6 repeat (:func:`tune`) while the
   mean settling ratio over the profile's steps improves by ``improvement`` and every run ends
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from servotune.design.envelope import (
    TRACKING_GAIN,
    Envelope,
    EnvelopeCheck,
    EnvelopeTargets,
    check_envelope,
    default_envelope,
    envelope_steps,
    simulate_steps,
    top_speed_rpm,
)
from servotune.kernel.contract import Controller, RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import JsonObject
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel, P2dModel
from servotune.kernel.motor import motor_with_ripple
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import PlantLike, simulate_closed_loop
from servotune.runtime.experiment import StaircaseExperiment, StepExperiment
from servotune.runtime.ripple_canceller import RippleCancelledController, RippleCanceller, at_fold
from servotune.sysid.p2d import fit_p2d, second_lag_report

if TYPE_CHECKING:
    from servotune.design.metrics import SegmentMetrics
    from servotune.runtime.backends import Backend
    from servotune.runtime.loop import RunResult
    from servotune.sysid.identify import IdentificationResult
from servotune.sysid.ripple import record_ripple, ripple_filter_s

AUTOTUNE_SCHEMA = "servotune.autotune/1"
PARAMETERS = ("K", "T", "L")
# The ripple canceller's adaptation time constant [s]: about ten periods of a ripple folded to
# 5 Hz, short enough to learn the ripple on the way up to a speed where it folds to near 0 Hz.
RIPPLE_ADAPT_S = 0.5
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
    structure_overshoot_percent : float
        With a structure model (a significant second lag of the step experiment), a design is
        verified only if its predicted overshoot on it, over the profile and the envelope, is at
        most this [%]: the designs' 2 % target plus the prediction's own error.
    profile_top_rpm : float or None
        The profile's middle set-point [RPM] (None: twice ``setpoint_rpm``). The autotune lowers
        it to the top speed the first design set holds with the envelope's headroom
        (:func:`fit_profile`), so that a high set-point is tuned on a profile the plant can run.
    envelope_design_overshoot_percent, envelope_design_settle_fraction : float
        With ``envelope``: the targets the envelope designs aim at on the design model, tighter than
        the nominal ones they are checked against (2 % overshoot; settled by max(2 × the limit,
        0.3 s)), so that a plant inside the box off its centre still holds those: the overshoot
        [%] and the fraction of the settling allowance (1: the nominal targets, no margin).
    moving_step : bool
        The step experiment steps between two moving levels (the operating point, the default):
        it holds the input of the set-point (or of the probe's speed, if higher) until settled, then
        steps to twice it, and only the record from shortly before the step is identified. False:
        a step from rest to the set-point's input, as before (a dead band then shows as a low K).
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
    structure_overshoot_percent: float = 2.5
    moving_step: bool = True
    profile_top_rpm: float | None = None
    envelope_design_overshoot_percent: float = 1.7
    envelope_design_settle_fraction: float = 0.9

    def __post_init__(self) -> None:
        def positive(name: str, hi: float | None = None) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0 \
                    or (hi is not None and v > hi):
                raise ValueError(f"{name} must be a number in (0, {hi if hi is not None else 'inf'}], got {v!r}")

        for name, hi in (("setpoint_rpm", 1000.0), ("band_percent", 20.0), ("sample_time_s", 1.0),
                         ("u_limit_v", 10.0), ("overshoot_ceiling_percent", 100.0), ("probe_s", 600.0),
                         ("segment_s", 600.0), ("step_at_s", 600.0), ("structure_overshoot_percent", 100.0)):
            positive(name, hi)
        if self.slew_v_per_s is not None:
            positive("slew_v_per_s")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 20):
            raise ValueError(f"max_iterations must be an integer in [1, 20], got {self.max_iterations!r}")
        for name in ("first_margin", "narrow_margin"):
            m = getattr(self, name)
            if len(m) != 3 or not all(isinstance(v, (int, float)) and 0.0 <= v < 1.0 for v in m):
                raise ValueError(f"{name} must be three fractions (K, T, L) in [0, 1), got {m!r}")
        if not 0.0 < self.envelope_design_overshoot_percent <= EnvelopeTargets().overshoot_percent:
            raise ValueError(f"envelope_design_overshoot_percent must be in (0, 2], got "
                             f"{self.envelope_design_overshoot_percent!r}")
        if not 0.5 <= self.envelope_design_settle_fraction <= 1.0:
            raise ValueError(f"envelope_design_settle_fraction must be in [0.5, 1], got "
                             f"{self.envelope_design_settle_fraction!r}")
        if not 0.0 <= self.improvement < 1.0:
            raise ValueError(f"improvement must be in [0, 1), got {self.improvement!r}")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0.0):
            raise ValueError(f"rest_s must be >= 0, got {self.rest_s!r}")
        top = self.profile_top_rpm
        if top is not None and not (isinstance(top, (int, float)) and self.setpoint_rpm < top <= 2 * self.setpoint_rpm):
            raise ValueError(f"profile_top_rpm must be in (setpoint_rpm, 2 × setpoint_rpm], got {top!r}")
        if self.segment_s < 20 * self.sample_time_s or self.probe_s <= self.step_at_s + 10 * self.sample_time_s:
            raise ValueError("segment_s must hold 20 samples, and probe_s must end well after step_at_s")

    @property
    def setpoint_v(self) -> float:
        return self.setpoint_rpm / RPM_PER_VOLT

    @property
    def band_fraction(self) -> float:
        return self.band_percent / 100.0

    def envelope_design_targets(self) -> EnvelopeTargets:
        """The nominal envelope targets tightened by the design margin (``envelope_design_*``)."""
        nominal, f = EnvelopeTargets(), self.envelope_design_settle_fraction
        return replace(nominal, overshoot_percent=self.envelope_design_overshoot_percent,
                       limit_ratio=f * nominal.limit_ratio, settle_floor_s=f * nominal.settle_floor_s)

    def profile(self):
        """The closed-loop profile: set-point, 2 × set-point (or ``profile_top_rpm``), set-point, ``segment_s`` each."""
        from servotune.kernel.scenarios import Scenario

        sp, d = self.setpoint_rpm, self.segment_s
        top = 2 * sp if self.profile_top_rpm is None else self.profile_top_rpm
        return Scenario("autotune", 3 * d, ((0.0, sp), (d, top), (2 * d, sp)))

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

    controller: RangedController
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

    def __init__(self, what: str, result: RunResult, steps: Sequence = ()) -> None:
        self.what, self.result, self.steps = what, result, tuple(steps)
        self.output_may_be_v = None if result.safe_stop_ok else float(result.u_v[-1])
        if result.ended == "completed" and not result.safe_stop_ok:
            super().__init__(f"the {what}'s final 0 V write failed: {result.reason}")
        else:
            super().__init__(f"the {what} ended early: {result.reason}")


def rig_step_record(step: str, log: str, result: RunResult) -> dict:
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


def check_rig_step(step: str, log: str, result: RunResult, steps: list) -> bool:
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


def _signal_number(result: RunResult) -> int | None:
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


# The envelope's feasible set is thin on the slow, long-delay plants (a K -20 %, T +20 %, L +30 %
# corner of the paper's model ends at margin 1.03-1.06 from the default 4000 candidates and 4
# starts, and at 0.971 from twice both): a design that misses its own targets, or the envelope at
# the nominal targets on its design model, is made once more with a larger search before the
# verification sees it, and the better of the two is kept (:func:`envelope_excess`).
PID_RETRY_SCALES = (1, 2)
# Where neither design aimed inside the targets meets its own windows and the nominal envelope (a
# long-delay plant such as random motor 1 of bench/motor.py, L 53 ms: margin 1.3 and 1.8 at 1.7 %,
# 5.7 % on a corner's first step), one more is made at the nominal targets themselves.


def envelope_excess(check: EnvelopeCheck) -> float:
    """How far an envelope check is from its targets: the worst of overshoot / its target,
    settling / its allowance and steady-state error / its allowance (<= 1: every step holds)."""
    w = check.worst()
    return max(w["overshoot_percent"] / check.targets.overshoot_percent, w["settle_over_allowed"],
               w["sse_over_allowed"])


def design_pid(model: FopdtModel, box: ModelBox, robust: bool, settings: AutotuneSettings,
               progress: Progress = None) -> tuple:
    """The envelope designer (the default with ``settings.envelope``): the pipeline's recommended
    2-DOF PID (``pid-opt``: back-calculation, set-point weights and filter), over the envelope of
    the design set; robust over ``box.models()``, else nominal on ``model``.

    The design model's envelope windows aim at :meth:`AutotuneSettings.envelope_design_targets`
    (a margin inside the nominal targets, for the true plant off the box's centre). A design whose
    exact margin on its windows exceeds 1 (it misses its own targets), or that misses the
    envelope at the nominal targets on ``model``, is made again with twice the pre-search and
    starts (``PID_RETRY_SCALES``); the one that holds the nominal envelope, else the one nearest
    to it (:func:`envelope_excess`), is kept.

    Without ``settings.envelope`` it is :func:`design_pidnn` (the paper's scenarios are the
    network's design; the PID's search then has nothing beyond them to hold).

    Returns
    -------
    (controller, data) : PidController, dict
        The controller and its controller-file object (``servotune design``'s schema).
    """
    if not settings.envelope:
        return design_pidnn(model, box, robust, settings, progress)
    from servotune.design.methods import (
        PID_ENVELOPE_CANDIDATES,
        PID_ENVELOPE_STARTS,
        DesignLoop,
        PidOptOptions,
        design_controller_file,
    )
    from servotune.design.search import SearchSettings
    from servotune.kernel.controller_file import controller_from_dict

    u = settings.u_limit_v
    models = box.models() if robust else [model]
    env = default_envelope(models, u)
    loop = DesignLoop(sample_time_s=settings.sample_time_s, u_min_v=-u, u_max_v=u)
    best: tuple = ()
    attempts = [(scale, settings.envelope_design_targets()) for scale in PID_RETRY_SCALES] + [(1, None)]
    for n, (scale, targets) in enumerate(attempts):
        search = SearchSettings(candidates=scale * PID_ENVELOPE_CANDIDATES, starts=scale * PID_ENVELOPE_STARTS)
        options = PidOptOptions(robust=robust, model_set=tuple(models) if robust else None, envelope=env,
                                settings=search, envelope_targets=targets)
        data = design_controller_file(model, "pid-opt", loop, options, progress=progress)
        ctrl = controller_from_dict(data, "the autotune's design")
        margin = data["optimisation"]["judgement"]["margin"]
        check = check_envelope(ctrl, model, env)
        held = margin is not None and margin <= 1.0 and check.ok
        # The first design that meets its own windows and the nominal envelope; else the nearest to it.
        key = (not held, envelope_excess(check), margin if margin is not None else math.inf)
        if not best or key < best[0]:
            best = (key, ctrl, data)
        if held:
            break
        if progress is not None and n + 1 < len(attempts):
            again = (f"{attempts[n + 1][0]} times the pre-search and starts" if attempts[n + 1][1] is not None
                     else "the nominal targets themselves")
            progress(f"the design misses its own targets (margin {margin:.3g}) or the nominal envelope (worst "
                     f"{key[1]:.3g} of the targets): again with {again}")
    return best[1], best[2]


def _profile_overshoots(controller: Controller, plants: Sequence[PlantLike], fopdt: Sequence[FopdtModel],
                        settings: AutotuneSettings) -> list[list[SegmentMetrics]]:
    """The set-point steps' metrics (``SegmentMetrics``) of the profile on each plant, judged against
    the limit of the matching FOPDT of ``fopdt``."""
    from servotune.design.metrics import segment_metrics
    from servotune.kernel.simulate import simulate_closed_loop

    scenario = settings.profile()
    u = settings.u_limit_v
    responses = []
    if all(isinstance(p, FopdtModel) for p in plants) and not isinstance(controller, RippleCancelledController):
        # (A ripple canceller steps in floats: its loops run one plant at a time, below.)
        fopdts = [p for p in plants if isinstance(p, FopdtModel)]  # all of them (the test above)
        resp = simulate_closed_loop(controller, fopdts, scenario, u_min_v=-u, u_max_v=u)
        y, uu = np.atleast_2d(resp.y_v), np.atleast_2d(resp.u_v)
        responses = [(resp.t_s, resp.r_v, y[i], uu[i]) for i in range(len(plants))]
    else:
        for p in plants:
            resp = simulate_closed_loop(controller, p, scenario, u_min_v=-u, u_max_v=u)
            responses.append((resp.t_s, resp.r_v, resp.y_v, resp.u_v))
    return [[s for s in segment_metrics(t, r, y, uu, scenario, m, -u, u, settings.band_fraction)
             if s.kind == "setpoint"] for (t, r, y, uu), m in zip(responses, fopdt, strict=True)]


def predicted_metrics(controller: RangedController, box: ModelBox, settings: AutotuneSettings,
                      structure: P2dModel | None = None, ripple: dict | None = None,
                      design_envelope: Envelope | None = None) -> dict:
    """Simulate the profile on every model of ``box``; the worst overshoot [%] and settling ratio.

    ``ok`` (the design is *verified*) holds the robust design's contract on the run's profile:
    every set-point step of every model settles, the first step (the design's event) stays within
    the overshoot ceiling on every model, and the whole profile does on the centre. The worst
    overshoot of the other steps over the corners is reported, not required (the robust search
    optimises only the design step on the corners). With ``settings.envelope`` and the envelope a
    design was made for (``design_envelope``, its controller file's) that envelope must also hold
    on the centre at the nominal targets (:func:`envelope_prediction`).

    With ``structure`` (the P2D the step experiment found when its second lag is significant: a
    plant the FOPDT box cannot hold, such as a tacho filter), the profile is also simulated on it:
    every step must settle and stay within ``structure_overshoot_percent`` there (over the
    envelope's steps too, with ``settings.envelope``), and the *predicted* overshoot
    (``predicted_overshoot_percent``, what the autotune reports) is the structure model's, not the
    FOPDT centre's (the closed-loop FOPDT of such a plant has a T biased high and predicts too
    little overshoot for the faster redesigns).

    Parameters
    ----------
    controller : step-contract controller
    box : ModelBox
        The design set (its centre and corners).
    settings : AutotuneSettings
    structure : P2dModel, optional
        The structure model (above).
    ripple : dict, optional
        :attr:`StepModel.ripple` (:func:`envelope_prediction`).
    design_envelope : Envelope, optional
        The envelope the design was made for; None: the box's default envelope, reported only.

    Returns
    -------
    dict
        ``models``, ``worst_overshoot_percent``, ``first_step_overshoot_percent``,
        ``centre_overshoot_percent``, ``worst_settling_ratio``, ``predicted_overshoot_percent``,
        ``ok``; with a structure model ``structure_overshoot_percent`` and ``structure``; with
        ``settings.envelope`` the envelope checks of :func:`envelope_prediction`.
    """
    models = box.models()
    worst_os = worst_ratio = first_os = centre_os = 0.0
    for i, steps in enumerate(_profile_overshoots(controller, models, models, settings)):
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
    out: JsonObject = {"models": len(models), "worst_overshoot_percent": worst_os,
                           "first_step_overshoot_percent": first_os, "centre_overshoot_percent": centre_os,
                           "worst_settling_ratio": _finite(worst_ratio), "predicted_overshoot_percent": centre_os}
    if structure is not None:
        steps = _profile_overshoots(controller, [structure], [box.centre], settings)[0]
        s_os = max((s.overshoot_percent or 0.0) for s in steps)
        settled = all(s.settling_ratio is not None for s in steps)
        ok = ok and settled and s_os <= min(ceiling, settings.structure_overshoot_percent)
        out.update(structure=structure.to_dict(), structure_overshoot_percent=s_os, predicted_overshoot_percent=s_os)
    if settings.envelope:
        envelope_out, envelope_ok = envelope_prediction(controller, box, settings, structure, ripple,
                                                        design_envelope)
        out.update(envelope_out)
        ok = ok and envelope_ok
    out["ok"] = bool(ok)
    return out


def envelope_prediction(controller: RangedController, box: ModelBox, settings: AutotuneSettings,
                        structure: P2dModel | None = None, ripple: dict | None = None,
                        design_envelope: Envelope | None = None) -> tuple[dict, bool]:
    """The envelope part of :func:`predicted_metrics`: what the written controller promises beyond
    the run's own profile, and whether the verification holds it.

    Required: the envelope the design was made for (``design_envelope``; None: the box's default
    envelope, reported only, as for a designer that knows no envelope) at the nominal targets on
    the box's centre (``envelope``; the envelope designs aim inside them,
    :meth:`AutotuneSettings.envelope_design_targets`) and, with a structure model, its overshoot
    within ``structure_overshoot_percent`` there.
    Reported: with the tacho's ripple named, the envelope on the identified plant with that ripple.
    (The robust targets on the box's eight corners are not checked: their held-input limits cost
    about 10 s per new box on the 2-core machine, against about 1 s for the centre's steps.)

    Returns
    -------
    (dict, bool)
        ``envelope`` (``ok``, :meth:`EnvelopeCheck.worst` and the ``design_targets``), and
        ``structure_envelope`` / ``ripple_envelope`` when they apply; whether it is verified.
    """
    env = design_envelope or default_envelope(box.models(), settings.u_limit_v)
    # (A ripple canceller is inert on the ripple-free FOPDT it takes its error against, the
    # centre: tests/runtime/test_ripple_canceller.py. The check steps every step at once in
    # arrays, which the canceller's float recursion does not take, so it runs without it.)
    inner = controller.inner if isinstance(controller, RippleCancelledController) else controller
    check = check_envelope(inner, box.centre, env)
    out: dict = {"envelope": {"ok": check.ok, **check.worst(),
                              "design_targets": asdict(settings.envelope_design_targets())}}
    ok = check.ok or design_envelope is None
    if structure is not None:
        # Required on the structure model (nothing else sees that plant), without the canceller
        # (structure_envelope says why).
        out["structure_envelope"] = structure_envelope(inner, box.centre, structure, env)
        ok = ok and out["structure_envelope"]["overshoot_percent"] <= settings.structure_overshoot_percent
    if ripple and ripple.get("pulses_per_rev"):
        # With the tacho's ripple named, the envelope on the identified plant with that ripple
        # (reported: what is left of the ripple in the true speed is the canceller's doing).
        centre = box.centre if structure is None else FopdtModel(
            box.centre.gain, structure.lag1_s, structure.dead_time_s + structure.lag2_s)
        out["ripple_envelope"] = ripple_envelope(controller, centre, ripple, env)
    return out, bool(ok)


def structure_envelope(controller: Controller, model: FopdtModel, structure: PlantLike, env: Envelope) -> dict:
    """The envelope's steps simulated on ``structure`` (any plant), judged as the nominal check.

    The autotune passes the controller without its ripple canceller, which is judged where the
    ripple is (:func:`ripple_envelope`): on the ripple-free P2D the canceller would adapt to the
    second lag its FOPDT misses alone (random motor 8: 16.9 % there, and no controller, where the
    true envelope off the fold is 2.3 %).

    Parameters
    ----------
    controller : step-contract controller
    model : FopdtModel
        The FOPDT whose held-input limits judge the settling.
    structure : P2dModel, Ce110Motor or Plant
        What is simulated.
    env : servotune.design.envelope.Envelope

    Returns
    -------
    dict
        ``overshoot_percent`` (worst), ``worst_step`` [from_rpm, to_rpm], ``sse_rpm`` (largest
        |steady-state error|), ``misses`` and ``steps``.
    """
    pairs = [(s.from_rpm, s.to_rpm) for s in envelope_steps(env)]
    rows = simulate_steps(controller, model, pairs, plant=structure)
    worst = max(rows, key=lambda r: r.overshoot_percent)
    return {"overshoot_percent": worst.overshoot_percent, "worst_step": [worst.from_rpm, worst.to_rpm],
            "sse_rpm": max(abs(r.steady_state_error_rpm) for r in rows),
            "misses": sum(not r.ok for r in rows), "steps": len(rows)}


HELD_PRE_S = 6.0  # held before each step of held_steps: twelve of the ripple canceller's RIPPLE_ADAPT_S


def held_steps(controller: RangedController, plant: PlantLike, steps: Sequence[tuple[float, float]],
               pre_s: float = HELD_PRE_S, segment_s: float = 4.0) -> list[dict]:
    """Each (from, to) step [RPM] from the steady state before it, reached from rest as a run reaches it.

    The loop starts at rest, holds ``from`` for ``pre_s`` (a ripple canceller adapts on the way
    there; on a plant with ripple a start settled at ``from`` with a fresh canceller is no steady
    state), then ``to`` for ``segment_s``. The overshoot and steady-state error as
    ``servotune.design.envelope`` defines them, on the plant's true output (a motor's noise- and
    ripple-free tacho).

    Parameters
    ----------
    controller : step-contract controller
    plant : FopdtModel, P2dModel, Ce110Motor or Plant
    steps : sequence of (float, float)
        (from_rpm, to_rpm) pairs.
    pre_s, segment_s : float
        The hold before the step and the watch after it [s].

    Returns
    -------
    list of dict
        Per step: ``from``, ``to`` [RPM], ``os`` [% of the step], ``sse`` (|mean of the last 10 %
        − to| [RPM]), ``osc_before`` and ``osc_after`` (half the true speed's peak-to-peak over
        the last second before the step and of the segment [RPM]).
    """
    ts = controller.sample_time_s
    k, second = int(round(pre_s / ts)), int(round(1.0 / ts))
    out = []
    for a, b in steps:
        scenario = Scenario("held step", pre_s + segment_s, ((0.0, a), (pre_s, b)))
        res = simulate_closed_loop(controller, plant, scenario, u_min_v=controller.u_min_v,
                                   u_max_v=controller.u_max_v)
        y = np.asarray(res.y_v) * RPM_PER_VOLT
        seg = y[k:]
        tail = seg[-max(1, int(math.ceil(0.1 * seg.size))):]
        direction = 1.0 if b > a else -1.0
        out.append({"from": a, "to": b, "os": max(0.0, float(np.max(direction * (seg - b)))) / abs(b - a) * 100.0,
                    "sse": abs(float(np.mean(tail)) - b), "osc_before": 0.5 * float(np.ptp(y[max(0, k - second):k])),
                    "osc_after": 0.5 * float(np.ptp(seg[-second:]))})
    return out


def ripple_envelope(controller: RangedController, model: FopdtModel, ripple: dict, env: Envelope) -> dict:
    """The envelope's steps (:func:`held_steps`) on the identified plant with the identified ripple.

    The plant is :func:`servotune.kernel.motor.motor_with_ripple` of ``model`` and ``ripple``
    (:attr:`StepModel.ripple`): what the autotune knows of the tacho, so that its prediction holds
    the part of the ripple a canceller leaves (or, without one, what the loop makes of it).

    Parameters
    ----------
    controller : step-contract controller
        As it runs (with its ripple canceller, if any).
    model : FopdtModel
        The identified plant (with a structure model: its FOPDT with the second lag in L).
    ripple : dict
        :attr:`StepModel.ripple` with ``pulses_per_rev``.
    env : servotune.design.envelope.Envelope

    Returns
    -------
    dict
        ``overshoot_percent`` (worst), ``worst_step`` [from_rpm, to_rpm], the same of the steps
        that neither start nor end where the ripple folds to 0 Hz
        (:func:`servotune.runtime.ripple_canceller.at_fold`: ``overshoot_percent_off_fold``,
        ``worst_step_off_fold``), ``sse_rpm`` (largest), ``steps`` and ``fold_steps``.
    """
    plant = motor_with_ripple(model, int(ripple["pulses_per_rev"]), float(ripple.get("source_fraction") or 0.0),
                              float(ripple.get("tacho_filter_s", 0.0)))
    rows = held_steps(controller, plant, [(s.from_rpm, s.to_rpm) for s in envelope_steps(env)])
    worst = max(rows, key=lambda r: r["os"])
    p, ts = int(ripple["pulses_per_rev"]), controller.sample_time_s
    off = [r for r in rows if not (at_fold(r["from"], p, ts) or at_fold(r["to"], p, ts))] or rows
    worst_off = max(off, key=lambda r: r["os"])
    return {"overshoot_percent": worst["os"], "worst_step": [worst["from"], worst["to"]],
            "overshoot_percent_off_fold": worst_off["os"], "worst_step_off_fold": [worst_off["from"], worst_off["to"]],
            "sse_rpm": max(r["sse"] for r in rows), "steps": len(rows), "fold_steps": len(rows) - len(off)}


def _interrupt_signal(exc: KeyboardInterrupt) -> int:
    """The signal behind a KeyboardInterrupt: SIGTERM, SIGHUP, SIGQUIT (``servotune.interrupts``) or SIGINT."""
    from servotune.interrupts import interrupt_signal

    return interrupt_signal(exc)


def _design(designer: Designer, model: FopdtModel, box: ModelBox, robust: bool, settings: AutotuneSettings,
            progress: Progress, stage: str, structure: P2dModel | None = None, ripple: dict | None = None) -> Design:
    import signal

    from servotune.interrupts import Terminated, received_signal

    t0 = time.perf_counter()
    try:
        ctrl, data = designer(model, box, robust, settings, progress)
        ctrl, data = ripple_cancelled(ctrl, data, model, ripple or {})
        # The envelope the design was made for is what its verification requires (a designer
        # that knows none, such as the tests' cheap ones, is judged on the profile).
        designed_for = Envelope.from_dict(data["envelope"]) if "envelope" in data else None
        predicted = predicted_metrics(ctrl, box, settings, structure, ripple, designed_for)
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


def _rest(backend: Backend, settings: AutotuneSettings, sleep: Callable[[float], None]) -> None:
    if getattr(backend, "name", "") != "sim" and settings.rest_s > 0:
        sleep(settings.rest_s)  # the output is at 0 V: let the motor stop, so the record starts from rest


def _open_loop(rig: RigSession, index: int, experiment: StepExperiment | StaircaseExperiment, log_name: str,
               model: FopdtModel | None = None):
    from servotune.runtime.experiment import run_step_experiment

    backend = rig.factory(index)
    _rest(backend, rig.settings, rig.sleep)
    realtime = getattr(backend, "name", "") != "sim"
    rig.files.append(log_name)
    return run_step_experiment(experiment, backend, rig.out / log_name, realtime, rig.settings.limits(),
                               model=model if rig.settings.follow_check else None)


def _identify_record(result, dead_time_max_s: float | None = None, from_s: float = -math.inf):
    from servotune.sysid.identify import identify

    t, u, y = (x[result.control_rows()] for x in (result.t_s, result.u_v, result.y_v))
    keep = t >= from_s - 1e-9
    return identify(t[keep], u[keep], y[keep], initial_state="settled",
                    check_second_lag=False, dead_time_max_s=dead_time_max_s)


def _closed_loop_run(rig: RigSession, index: int, controller: RangedController, log_name: str,
                     model: FopdtModel | None = None):
    from servotune.runtime.loop import LoopSettings, run

    settings = rig.settings
    backend = rig.factory(index)
    _rest(backend, settings, rig.sleep)
    reference = settings.profile().reference_v(settings.sample_time_s)
    realtime = getattr(backend, "name", "") != "sim"
    rig.files.append(log_name)
    return run(controller, backend, reference, LoopSettings(settings.sample_time_s, realtime), settings.limits(),
               rig.out / log_name, model=model if settings.follow_check else None)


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
# The steps of the autotune and the typed values passed between them


@dataclass(frozen=True)
class RigSession:
    """What every rig step of one autotune shares; ``files`` and ``steps`` fill as the steps run.

    Attributes
    ----------
    factory : callable
        ``factory(i)``: a fresh backend for the i-th rig step.
    settings : AutotuneSettings
    out : Path
        The output folder.
    sleep, say : callable
        The rest between rig steps, and the progress lines.
    files, steps : list
        The files written, and the ``rig_step_record`` of each rig step.
    """

    factory: Callable[[int], Backend]
    settings: AutotuneSettings
    out: Path
    sleep: Callable[[float], None]
    say: Callable[[str], None]
    files: list
    steps: list


@dataclass(frozen=True)
class Probe:
    """The probe: a short step from rest, identified roughly (nothing is known of the plant before it).

    Attributes
    ----------
    model : FopdtModel
        Its FOPDT (from rest: a dead band shows in it as a low K).
    probe_v : float
        Its input [V].
    """

    model: FopdtModel
    probe_v: float


@dataclass(frozen=True)
class StepPlan:
    """The step experiment: ``from_v`` [V] held from rest until settled, a step to ``to_v`` [V] at
    ``at_s`` [s], ``duration_s`` [s] in all; identified from ``fit_from_s`` [s] on, where the plant
    is settled at ``from_v``. With ``steps`` > 1 the input goes back and forth between the two
    levels, each held ``at_s``, for that many steps."""

    from_v: float
    to_v: float
    at_s: float
    duration_s: float
    fit_from_s: float
    steps: int = 1

    def experiment(self, sample_time_s: float) -> StepExperiment | StaircaseExperiment:
        """The open-loop schedule (``servotune.runtime.experiment``)."""
        if self.steps == 1:
            return StepExperiment(self.from_v, self.to_v, self.at_s, self.duration_s, sample_time_s)
        levels = tuple(self.to_v if i % 2 else self.from_v for i in range(self.steps + 1))
        return StaircaseExperiment(levels, self.at_s, sample_time_s)


@dataclass(frozen=True)
class StepModel:
    """The step experiment's identification at the operating point.

    Attributes
    ----------
    identification : servotune.sysid.identify.IdentificationResult
        The FOPDT and its 95 % intervals.
    plan : StepPlan
        The experiment it was identified from.
    structure : P2dModel or None
        The P2D of the same record when its second lag is significant (a tacho filter, or a lag
        the FOPDT folds into T and L): the verification and the prediction use it as well.
    second_lag : dict
        :func:`servotune.sysid.p2d.second_lag_report` of that test (empty if not run).
    ripple : dict
        The tacho's commutator ripple on the record's held levels
        (:func:`servotune.sysid.ripple.record_ripple`): ``pulses_per_rev`` (None unless named),
        ``ripple_fraction`` and the ``tacho_filter_s`` the canceller models (the structure
        model's second lag, else 0). With ``pulses_per_rev``, every design runs with the ripple
        cancelled (:func:`ripple_cancelled`).
    """

    identification: IdentificationResult
    plan: StepPlan
    structure: P2dModel | None = None
    second_lag: dict = field(default_factory=dict)
    ripple: dict = field(default_factory=dict)

    @property
    def model(self) -> FopdtModel:
        return self.identification.model

    def to_dict(self) -> dict:
        return {**self.identification.to_dict(), "step_experiment": dict(self.plan.__dict__),
                "second_lag": dict(self.second_lag),
                "structure": None if self.structure is None else self.structure.to_dict(),
                "ripple": dict(self.ripple)}


@dataclass(frozen=True)
class ClosedLoopEstimate:
    """A closed-loop run's re-identification (:func:`reidentify`); ``model`` None if the fit failed."""

    model: FopdtModel | None
    ci95: dict
    fitted_y: np.ndarray | None = field(repr=False)
    fit_percent: float | None
    time_s: float


@dataclass(frozen=True)
class Tuning:
    """Where the tuning stands between its steps: the model set, the design to run next, what ran.

    ``stopped`` is empty while the tuning goes on, else why it stopped; ``best`` the best run
    accepted so far (the final controller's).
    """

    box: ModelBox
    current: Design | None
    iterations: tuple = ()
    best: Iteration | None = None
    stopped: str = ""
    signum: int | None = None
    output_may_be_v: float | None = None
    design_times_s: dict = field(default_factory=dict)


# Steps of the experiment between moving levels, up and down: one step of a CE110 at 0.5 RPM of
# noise does not show a 17 ms tacho filter as a significant second lag; five do.
MOVING_STEPS = 5
# The probe's input at least this [V] (when stepping between moving levels): enough to break away
# from any static friction of the range (up to 0.52 V), whatever the set-point.
PROBE_MIN_V = 1.0


def probe_step(rig: RigSession) -> Probe:
    """*Probe*: a step from rest to half the set-point's voltage (at least ``PROBE_MIN_V``), identified.

    Parameters
    ----------
    rig : RigSession

    Returns
    -------
    Probe

    Raises
    ------
    RigStepFailed
        It ended early, or its final 0 V write failed.
    servotune.kernel.errors.InputError
        K <= 0 (reversed wiring).
    """
    settings = rig.settings
    probe_v = 0.5 * settings.setpoint_v
    if settings.moving_step:
        probe_v = max(probe_v, PROBE_MIN_V)
    probe_v = min(probe_v, 0.5 * settings.u_limit_v)
    rig.say(f"probe: 0 -> {probe_v:.3g} V for {settings.probe_s:g} s")
    result = _open_loop(rig, 0, StepExperiment(0.0, probe_v, settings.step_at_s, settings.probe_s,
                                               settings.sample_time_s), "probe.csv")
    if not check_rig_step("probe", "probe.csv", result, rig.steps) or result.ended != "completed":
        raise RigStepFailed("probe", result, rig.steps)
    model = _identify_record(result).model
    if model.gain <= 0:
        raise InputError(f"the probe gives K = {model.gain:.4g} <= 0: check the wiring (a reverse-acting "
                         "plant is not autotuned)")
    return Probe(model, probe_v)


def plan_step(probe: Probe, settings: AutotuneSettings) -> StepPlan:
    """The step experiment's schedule from the probe (pure).

    Between moving levels (``settings.moving_step``): the lower level is the input of the
    set-point or of the probe's own speed, whichever is faster, held for 8 (T + L) of the probe
    model (at least 2 s); the step goes to twice that input (at most 90 % of the clamp) and is
    watched for 10 (T + L) (at least 2 s). The probe's K is low by the dead band's share of its
    input, so y/K overestimates the input of every speed above the probe's own: the lower level
    is moving. The fit starts 2 (T + L) (at least 0.5 s) before the step. From rest: a step to the
    set-point's input, as before.

    Parameters
    ----------
    probe : Probe
    settings : AutotuneSettings

    Returns
    -------
    StepPlan

    Raises
    ------
    servotune.kernel.errors.InputError
        The levels do not fit within the clamp.
    """
    k = probe.model.gain
    settle_s = probe.model.time_constant_s + probe.model.dead_time_s
    watch_s = max(2.0, 10.0 * settle_s)
    low_v = max(settings.setpoint_v, k * probe.probe_v if settings.moving_step else 0.0) / k
    if abs(low_v) > 0.95 * settings.u_limit_v:
        raise InputError(f"holding {settings.setpoint_rpm:g} RPM needs about {low_v:.3g} V (probe K = "
                         f"{k:.3g}), beyond the clamp ±{settings.u_limit_v:g} V")
    if not settings.moving_step:
        return StepPlan(0.0, low_v, settings.step_at_s, settings.step_at_s + watch_s, 0.0)
    high_v = min(2.0 * low_v, 0.9 * settings.u_limit_v)
    if high_v < 1.2 * low_v:
        raise InputError(f"no room within the clamp ±{settings.u_limit_v:g} V for a step above the {low_v:.3g} V "
                         f"that holds {settings.setpoint_rpm:g} RPM (probe K = {k:.3g}): lower --setpoint")
    hold_s = max(2.0, 6.0 * settle_s)
    steps = MOVING_STEPS
    return StepPlan(low_v, high_v, hold_s, (steps + 1) * hold_s, hold_s - max(0.5, 2.0 * settle_s), steps)


def step_experiment(rig: RigSession, probe: Probe, plan: StepPlan) -> RunResult:
    """*Step*: run the planned step experiment (the follow check on the probe's model).

    Parameters
    ----------
    rig : RigSession
    probe : Probe
    plan : StepPlan

    Returns
    -------
    servotune.runtime.loop.RunResult

    Raises
    ------
    RigStepFailed
        It ended early, or its final 0 V write failed.
    """
    m = probe.model
    rig.say(f"probe model K {m.gain:.4g}, T {m.time_constant_s:.4g} s, L {m.dead_time_s:.4g} s; step experiment "
            f"{plan.from_v:.3g} -> {plan.to_v:.3g} V at {plan.at_s:.3g} s for {plan.duration_s:.3g} s")
    result = _open_loop(rig, 1, plan.experiment(rig.settings.sample_time_s), "step.csv", m)
    if not check_rig_step("step experiment", "step.csv", result, rig.steps) or result.ended != "completed":
        raise RigStepFailed("step experiment", result, rig.steps)
    return result


def identify_step(result: RunResult, plan: StepPlan, settings: AutotuneSettings) -> StepModel:
    """*Identify*: the FOPDT of the step experiment's record from ``plan.fit_from_s`` on, with its 95 %
    intervals, and (between moving levels) the P2D test of a second lag on the same record.

    Parameters
    ----------
    result : servotune.runtime.loop.RunResult
        The step experiment.
    plan : StepPlan
    settings : AutotuneSettings

    Returns
    -------
    StepModel
    """
    lag_max_s = max(0.3 * (plan.duration_s - plan.fit_from_s), 5 * settings.sample_time_s)
    ident = _identify_record(result, lag_max_s, plan.fit_from_s)
    if not settings.moving_step:
        return StepModel(ident, plan)
    t, u, y = (x[result.control_rows()] for x in (result.t_s, result.u_v, result.y_v))
    keep = t >= plan.fit_from_s - 1e-9
    with np.errstate(all="ignore"):
        fit = fit_p2d(t[keep], u[keep], y[keep], ident.model, lag_max_s)
    ssr = float(ident.residuals["rms_v"]) ** 2 * int(keep.sum())
    report = second_lag_report(int(keep.sum()), ssr, settings.sample_time_s, fit)
    structure = fit.model if report["significant"] else None
    return StepModel(ident, plan, structure, report, _step_ripple(t[keep], u[keep], y[keep], structure))


def _step_ripple(t, u, y, structure: P2dModel | None) -> dict:
    """The ripple of the step experiment's held levels, as :class:`StepModel` keeps it."""
    try:
        report = record_ripple(t, u, y)
    except ValueError:
        return {}
    # The canceller needs the tacho filter τ (its phase and gain at the ripple's frequency): the
    # second lag the P2D test finds, else what the ripple's fraction at the levels' speeds says.
    pulses = report.pulses_per_rev
    if not pulses:
        return {"pulses_per_rev": None, "ripple_fraction": report.ripple_fraction, "tacho_filter_s": 0.0}
    tau, fraction = ripple_filter_s(report, pulses)
    if structure is not None:
        tau = float(min(structure.lag2_s, 0.1))
        fraction = float(np.median([r["amplitude_v"] / abs(r["y_v"]) * math.hypot(1.0, pulses * r["y_v"] * tau
                                    * RPM_PER_VOLT * 2.0 * math.pi / 60.0)
                                    for r in report.levels if r["significant"] and abs(r["y_v"]) > 0.0]))
    # ripple_fraction: as the tacho's filter passes it at the levels; source_fraction: before it.
    return {"pulses_per_rev": pulses, "ripple_fraction": report.ripple_fraction, "tacho_filter_s": tau,
            "source_fraction": fraction}


def ripple_cancelled(controller: RangedController, data: dict, model: FopdtModel,
                     ripple: dict) -> tuple[RangedController, dict]:
    """``controller`` with the tacho's ripple cancelled, and its file object, when ``ripple`` names
    the pulses per revolution (else both unchanged).

    Parameters
    ----------
    controller : step-contract controller
    data : dict
        Its controller-file object.
    model : FopdtModel
        The design model: what the canceller's LMS takes its error against.
    ripple : dict
        :attr:`StepModel.ripple`.

    Returns
    -------
    (controller, data)
        Wrapped in :class:`servotune.runtime.ripple_canceller.RippleCancelledController`, the
        file with ``compensation.ripple`` (``servotune run`` and ``simulate`` apply it).
    """
    if not ripple.get("pulses_per_rev"):
        return controller, data
    # |W| at most 2.5 times the fraction found (and 5 %): a guard against a weight thrown by a
    # transient the model misses, with room for the fraction's error.
    fraction = float(ripple.get("source_fraction") or 0.02)
    canceller = RippleCanceller(int(ripple["pulses_per_rev"]), model, adapt_s=RIPPLE_ADAPT_S,
                                tacho_filter_s=float(ripple.get("tacho_filter_s", 0.0)),
                                max_fraction=min(0.05, 2.5 * fraction))
    comp = {**(data.get("compensation") or {}), "ripple": canceller.to_dict()}
    return RippleCancelledController(controller, canceller), {**data, "compensation": comp}


def fit_profile(settings: AutotuneSettings, step: StepModel) -> AutotuneSettings:
    """The settings with the profile's middle set-point lowered to what the first design set holds.

    The top is :func:`servotune.design.envelope.top_speed_rpm` of the first box's models (10 % of
    the clamp free under the envelope's largest load); the profile keeps twice the set-point when
    that is lower, and is left alone when the top is within 10 % of the set-point itself (the
    holdable check that follows says whether it can run).

    Parameters
    ----------
    settings : AutotuneSettings
    step : StepModel

    Returns
    -------
    AutotuneSettings
    """
    box = widened_box(step.model, step.identification.ci95, settings.first_margin)
    try:
        top = top_speed_rpm(box.models(), settings.u_limit_v)
    except InputError:
        return settings
    sp = settings.setpoint_rpm
    if top >= 2 * sp or top <= 1.1 * sp:
        return settings
    return replace(settings, profile_top_rpm=float(top))


def first_design(designer: Designer, step: StepModel, settings: AutotuneSettings, say: Callable[[str], None],
                 progress: Progress) -> Tuning:
    """*Design* and *verify*: the robust design over the step model's intervals widened by ``first_margin``.

    Parameters
    ----------
    designer : callable
    step : StepModel
    settings : AutotuneSettings
    say, progress : callable
        Progress lines of the autotune and of the design.

    Returns
    -------
    Tuning
        Stopped if the design fails its verification or is interrupted.
    """
    box = widened_box(step.model, step.identification.ci95, settings.first_margin)
    say("robust design over " + ", ".join(f"{p} [{lo:.4g}, {hi:.4g}]" for p, (lo, hi) in box.intervals.items())
        + ("" if step.structure is None else f"; verified on the P2D too (T2 {step.structure.lag2_s:.3g} s)"))
    try:  # nothing is driven while a design runs: an interrupt ends the tuning with what was done
        design = _design(designer, step.model, box, True, settings, progress, "robust", step.structure, step.ripple)
    except KeyboardInterrupt as exc:
        return Tuning(box, None, stopped="interrupted during the first design", signum=_interrupt_signal(exc))
    stopped = "" if design.predicted["ok"] else "the first design failed its verification in simulation"
    return Tuning(box, design, stopped=stopped, design_times_s={"design_1_s": design.time_s})


def reidentify(signals: tuple, design: Design, settings: AutotuneSettings) -> ClosedLoopEstimate:
    """*Re-identify*: the indirect closed-loop fit of a run's log with its known controller.

    Its intervals are widened by the residual's structure factor when that is clear
    (:func:`_structure_widened`).

    Parameters
    ----------
    signals : tuple of numpy.ndarray
        (t, r, y, u) of the run's control rows.
    design : Design
        The design that ran (its controller, and its model as the fit's start).
    settings : AutotuneSettings

    Returns
    -------
    ClosedLoopEstimate
        ``model`` None if the fit failed (its reason is not kept: the design model stays).
    """
    from servotune.sysid.closed_loop import fit_closed_loop

    t0 = time.perf_counter()
    try:
        t, r, y, u = signals
        # The fit simulates the loop without the tacho's ripple: a ripple canceller there has
        # nothing to cancel, and the controller it wraps is the loop's (and steps many models at once).
        known = design.controller.inner if isinstance(design.controller, RippleCancelledController) \
            else design.controller
        fit = fit_closed_loop(t, r, y, known, u_v=u, start=design.model,
                              noise_draws=settings.closed_loop_noise_draws)
        ci = {k: (float(lo), float(hi)) for k, (lo, hi) in fit.ci95.items()}
        ci = _structure_widened(ci, fit.model, fit.residual_v, signals[1], settings.sample_time_s)
        if not (fit.model.gain > 0 and all(math.isfinite(v) for iv in ci.values() for v in iv)):
            raise ValueError("no finite intervals")
    except ValueError:
        return ClosedLoopEstimate(None, {}, None, None, time.perf_counter() - t0)
    return ClosedLoopEstimate(fit.model, ci, fit.fitted_v, fit.fit_percent, time.perf_counter() - t0)


def judge(index: int, design: Design, signals: tuple, estimate: ClosedLoopEstimate, best: Iteration | None,
          settings: AutotuneSettings, times_s: dict) -> tuple[Iteration, str]:
    """*Run*'s verdict: the run's noise-separated metrics, and accepted, unsafe or no improvement.

    Parameters
    ----------
    index : int
        The run's number (1, 2, …).
    design : Design
        The design that ran.
    signals : tuple of numpy.ndarray
        (t, r, y, u) of its control rows.
    estimate : ClosedLoopEstimate
        Its re-identification.
    best : Iteration or None
        The best accepted run so far.
    settings : AutotuneSettings
    times_s : dict
        The run's stage times.

    Returns
    -------
    (Iteration, str)
        The iteration, and why the tuning stops here ("" to go on).
    """
    limit_model = estimate.model or design.model
    measured = run_metrics(signals, limit_model, settings, estimate.fitted_y)
    # The ceiling is a safety limit: held on the logged peak as it is, noise included.
    unsafe_os = measured.raw_overshoot_percent > settings.overshoot_ceiling_percent
    stopped = ""
    if unsafe_os or not math.isfinite(measured.worst_ratio):
        outcome = ("unsafe: overshoot above the ceiling" if unsafe_os
                   else "unsafe: a step did not settle") + (": rolled back" if best else "")
        stopped = f"run {index}: {outcome}"
    elif best is not None and measured.mean_ratio >= (1.0 - settings.improvement) * run_metrics(
            best.signals, limit_model, settings, best.fitted_y).mean_ratio:
        outcome = "no improvement: kept the previous controller"
        stopped = f"run {index}: no improvement"
    else:
        outcome = "accepted"
    it = Iteration(index, design, f"iter{index}_run.csv", "completed", "", estimate.model, estimate.ci95,
                   measured.segments, measured.worst_ratio, measured.first_ratio, measured.overshoot_percent,
                   outcome, times_s, signals, measured.mean_ratio, measured.raw_worst_ratio,
                   measured.raw_overshoot_percent, measured.noise_rpm, estimate.fitted_y)
    return it, stopped


def _current(tuning: Tuning) -> Design:
    """The design to run next; a tuning without one has stopped, and nothing runs then."""
    if tuning.current is None:
        raise RuntimeError(f"no design to run: the tuning stopped ({tuning.stopped})")
    return tuning.current


def _ended_early(tuning: Tuning, index: int, result: RunResult, signals: tuple, times_s: dict,
                 rig: RigSession) -> Tuning:
    """A run that did not end normally, or whose final 0 V write failed: not judged, not accepted."""
    name, design, best = f"iter{index}_run.csv", _current(tuning), tuning.best
    signum = _signal_number(result)
    if not check_rig_step(f"run {index}", name, result, rig.steps):
        # Nothing more may run while the output may be driven.
        driven = float(result.u_v[-1])
        outcome = (f"the final 0 V write failed: the output may still be driven at {driven:g} V"
                   + (": rolled back" if best else ""))
        stopped = f"run {index}: {outcome}"
    elif result.ended != "completed":
        driven = None
        outcome = ("stopped by a signal" if signum else f"failed ({result.ended})") + (": rolled back" if best else "")
        stopped = f"run {index}: {result.reason}"
    else:
        return tuning
    it = Iteration(index, design, name, result.ended, result.reason, None, {}, (), math.inf, None, math.nan,
                   outcome, times_s, signals)
    return replace(tuning, iterations=tuning.iterations + (it,), stopped=stopped, signum=signum,
                   output_may_be_v=driven)


def run_step(rig: RigSession, tuning: Tuning, index: int) -> Tuning:
    """*Run* the current design over the profile, *re-identify* the plant from its log, and judge it.

    Parameters
    ----------
    rig : RigSession
    tuning : Tuning
        Its ``current`` design runs.
    index : int
        The run's number.

    Returns
    -------
    Tuning
        With the new iteration; stopped when the run says so.
    """
    from servotune.kernel.controller_file import write_controller_file
    from servotune.kernel.model_file import write_model_file

    design, name = _current(tuning), f"iter{index}"
    write_controller_file(rig.out / f"{name}_controller.json", design.data)
    rig.files.append(f"{name}_controller.json")
    rig.say(f"closed-loop run {index} ({design.stage} design)")
    t_run = time.perf_counter()
    result = _closed_loop_run(rig, 1 + index, design.controller, f"{name}_run.csv", design.model)
    times_s = {"run_s": time.perf_counter() - t_run, "design_s": design.time_s}
    rows = result.control_rows()
    signals = (result.t_s[rows], result.r_v[rows], result.y_v[rows], result.u_v[rows])
    early = _ended_early(tuning, index, result, signals, times_s, rig)
    if early is not tuning:
        return early
    estimate = reidentify(signals, design, rig.settings)
    if estimate.model is None:
        rig.say(f"closed-loop identification of run {index} failed; the design model is kept")
    else:
        write_model_file(rig.out / f"{name}_model.json",
                         {**estimate.model.to_dict(), "ci95": {k: list(v) for k, v in estimate.ci95.items()},
                          "method": "closed-loop indirect output-error (servotune.sysid.closed_loop)",
                          "fit_percent": estimate.fit_percent, "source": {"file": f"{name}_run.csv"}})
        rig.files.append(f"{name}_model.json")
    it, stopped = judge(index, design, signals, estimate, tuning.best, rig.settings,
                        {**times_s, "identify_s": estimate.time_s})
    it = replace(it, ended=result.ended, reason=result.reason)
    rig.say(f"run {index}: settling ratio mean {it.mean_ratio:.3g}, worst {it.settling_ratio:.3g}, overshoot "
            f"{it.overshoot_percent:.3g} % (logged as is: worst ratio {it.raw_settling_ratio:.3g}, overshoot "
            f"{it.raw_overshoot_percent:.3g} %): {it.outcome}")
    return replace(tuning, iterations=tuning.iterations + (it,), best=it if it.outcome == "accepted" else tuning.best,
                   stopped=stopped)


def keep_structure_error(box: ModelBox, step: StepModel, fit_model: FopdtModel, fit_ci95: dict) -> ModelBox:
    """The box, widened to hold the step experiment's estimate of each parameter it disagrees on.

    Two experiments see the same FOPDT plant alike, within their intervals; a plant that is not an
    FOPDT (a tacho filter, friction) is seen differently by an open-loop step and by a closed loop
    (the closed-loop T of a tacho lag is biased high). A difference beyond the two 95 % half-widths
    combined is model-structure error, and the box must not be narrowed below it.

    Parameters
    ----------
    box : ModelBox
        The narrowed box.
    step : StepModel
        The step experiment's identification.
    fit_model : FopdtModel
        The closed-loop estimate.
    fit_ci95 : dict
        Its 95 % intervals.

    Returns
    -------
    ModelBox
        ``box`` itself when they agree.
    """
    ol, ci = step.model, step.identification.ci95
    out = dict(box.intervals)
    for p, a, b in zip(PARAMETERS, (ol.gain, ol.time_constant_s, ol.dead_time_s),
                       (fit_model.gain, fit_model.time_constant_s, fit_model.dead_time_s)):
        if p not in ci or p not in fit_ci95:
            continue
        half_a, half_b = 0.5 * (ci[p][1] - ci[p][0]), 0.5 * (fit_ci95[p][1] - fit_ci95[p][0])
        if abs(a - b) > math.hypot(half_a, half_b):
            out[p] = (min(out[p][0], a), max(out[p][1], a))
    return box if out == box.intervals else ModelBox(box.centre, out)


def narrow(box: ModelBox, last: Iteration, step: StepModel, settings: AutotuneSettings,
           say: Callable[[str], None]) -> ModelBox:
    """*Narrow*: the box intersected with the last run's intervals widened by ``narrow_margin``, never
    below the structure error (:func:`keep_structure_error`).

    Parameters
    ----------
    box : ModelBox
        The current design set.
    last : Iteration
        The last run; it has a closed-loop model.
    step : StepModel
    settings : AutotuneSettings
    say : callable

    Returns
    -------
    ModelBox
    """
    if last.fit_model is None:  # nothing to narrow with (tune stops before this)
        return box
    new, overlap = narrowed_box(box, widened_box(last.fit_model, last.fit_ci95, settings.narrow_margin))
    if not overlap:
        say("the closed-loop intervals do not overlap the previous set: the plant changed; the new set alone")
    kept = keep_structure_error(new, step, last.fit_model, last.fit_ci95)
    if kept is not new:
        say("the step experiment and the closed loop disagree beyond their intervals (structure error): the set "
            "keeps both, " + ", ".join(f"{p} [{lo:.4g}, {hi:.4g}]" for p, (lo, hi) in kept.intervals.items()))
    return structure_centred(kept, step)


def structure_centred(box: ModelBox, step: StepModel) -> ModelBox:
    """With a structure model, the box recentred on the FOPDT that puts its second lag into the dead time.

    The closed-loop FOPDT of a plant with a second lag has a T biased high (the lag is read as
    slowness), and a nominal design for it overshoots on the plant. The FOPDT (K of the box's
    centre, the closed loop's; T1; L + T2 of the structure model) is what the open-loop fit of
    such a plant gives, and a design for it is the cautious one. The box is widened to hold it.

    Parameters
    ----------
    box : ModelBox
    step : StepModel

    Returns
    -------
    ModelBox
        ``box`` itself without a structure model.
    """
    s = step.structure
    if s is None:
        return box
    centre = FopdtModel(box.centre.gain, s.lag1_s, s.dead_time_s + s.lag2_s)
    values = dict(zip(PARAMETERS, (centre.gain, centre.time_constant_s, centre.dead_time_s)))
    return ModelBox(centre, {p: (min(lo, values[p]), max(hi, values[p])) for p, (lo, hi) in box.intervals.items()})


def redesign(designer: Designer, tuning: Tuning, box: ModelBox, step: StepModel, settings: AutotuneSettings,
             say: Callable[[str], None], progress: Progress, number: int) -> Tuning:
    """*Design* and *verify* again on the narrowed box: the nominal design for its centre, verified on
    the box's nine models (and the structure model), else the robust design over the box.

    Parameters
    ----------
    designer : callable
    tuning : Tuning
    box : ModelBox
        The narrowed set.
    step : StepModel
    settings : AutotuneSettings
    say, progress : callable
    number : int
        The design's number (2 for the first redesign).

    Returns
    -------
    Tuning
        With the new design as ``current``; stopped if it fails its verification or is interrupted.
    """
    try:
        candidate = _design(designer, box.centre, box, False, settings, progress, "nominal", step.structure,
                            step.ripple)
        if not candidate.predicted["ok"]:
            say("the nominal redesign fails its verification on the narrowed set: robust design over it")
            robust = _design(designer, box.centre, box, True, settings, progress, "robust (nominal not verified)",
                             step.structure, step.ripple)
            candidate = replace(robust, time_s=robust.time_s + candidate.time_s)
    except KeyboardInterrupt as exc:
        return replace(tuning, box=box, signum=_interrupt_signal(exc), stopped=f"interrupted during redesign {number}")
    times = {**tuning.design_times_s, f"design_{number}_s": candidate.time_s}
    if not candidate.predicted["ok"]:
        return replace(tuning, box=box, design_times_s=times,
                       stopped=f"redesign {number} failed its verification in simulation")
    return replace(tuning, box=box, current=candidate, design_times_s=times)


def tune(rig: RigSession, designer: Designer, step: StepModel, tuning: Tuning, progress: Progress) -> Tuning:
    """Run, re-identify, narrow and redesign while each run is better, at most ``max_iterations`` runs.

    Parameters
    ----------
    rig : RigSession
    designer : callable
    step : StepModel
    tuning : Tuning
        After the first design.
    progress : callable

    Returns
    -------
    Tuning
        Stopped, with the reason.
    """
    settings = rig.settings
    for i in range(1, settings.max_iterations + 1):
        if tuning.stopped:
            break
        tuning = run_step(rig, tuning, i)
        if tuning.stopped or i == settings.max_iterations:
            return replace(tuning, stopped=tuning.stopped or f"{settings.max_iterations} closed-loop runs (the most)")
        if tuning.iterations[-1].fit_model is None:
            return replace(tuning, stopped=f"run {i}: no closed-loop model to narrow the set with")
        box = narrow(tuning.box, tuning.iterations[-1], step, settings, rig.say)
        tuning = redesign(designer, tuning, box, step, settings, rig.say, progress, i + 1)
    return tuning


def _final_result(rig: RigSession, probe: Probe, step: StepModel, tuning: Tuning, times: dict) -> AutotuneResult:
    """Write the best run's controller as ``controller.json`` (if one ran safely); the result."""
    from servotune.kernel.controller_file import write_controller_file

    best, final_data = tuning.best, None
    if best is not None:
        final_data = {**best.design.data, "autotune": {**best.design.data["autotune"], "iteration": best.index,
                                                       "measured_settling_ratio": _finite(best.settling_ratio),
                                                       "measured_mean_ratio": _finite(best.mean_ratio),
                                                       "measured_overshoot_percent": best.overshoot_percent}}
        write_controller_file(rig.out / "controller.json", final_data)
        rig.files.append("controller.json")
    return AutotuneResult(rig.settings, probe.model, step.to_dict(), tuning.iterations,
                          None if best is None else best.index, final_data, tuning.stopped, tuning.signum,
                          times, tuple(rig.files), tuple(rig.steps), tuning.output_may_be_v)


# ---------------------------------------------------------------------------------------------
# The autotune


def autotune(backend_factory: Callable[[int], Backend], settings: AutotuneSettings, out_dir,
             designer: Designer | None = None, progress: Progress = None,
             sleep: Callable[[float], None] = time.sleep, rig_steps: list | None = None) -> AutotuneResult:
    """Tune a PIDNN on the plant behind ``backend_factory`` (see the module docstring).

    The steps: :func:`probe_step`, :func:`plan_step` and :func:`step_experiment`,
    :func:`identify_step`, :func:`first_design` (design and verify), then :func:`tune`
    (:func:`run_step`: run, :func:`reidentify` and :func:`judge`; :func:`narrow`; :func:`redesign`).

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
        :func:`design_pid` (the 2-DOF PID over the envelope; :func:`design_pidnn` without
        ``settings.envelope``).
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
    from servotune.kernel.model_file import write_model_file
    from servotune.runtime.safety import check_setpoints_holdable

    say = progress or (lambda text: None)
    rig = RigSession(backend_factory, settings, Path(out_dir), sleep, say, [], [] if rig_steps is None else rig_steps)
    if 2 * settings.setpoint_v >= 10.0:
        raise InputError(f"the profile's 2 × {settings.setpoint_rpm:g} RPM reaches the tacho's 10 V (2000 RPM) "
                         "full scale")
    t0 = time.perf_counter()
    probe = probe_step(rig)
    plan = plan_step(probe, settings)
    step = identify_step(step_experiment(rig, probe, plan), plan, settings)
    write_model_file(rig.out / "model_step.json", step.identification.to_dict())
    rig.files.append("model_step.json")
    times = {"experiments_s": time.perf_counter() - t0}
    m = step.model
    say(f"identified K {m.gain:.4g}, T {m.time_constant_s:.4g} s, L {m.dead_time_s:.4g} s"
        + ("" if step.structure is None else f"; a second lag T2 {step.structure.lag2_s:.3g} s is significant"))
    if step.ripple.get("pulses_per_rev"):
        say(f"tacho ripple at {step.ripple['pulses_per_rev']} pulses per revolution "
            f"({100 * (step.ripple['ripple_fraction'] or 0.0):.2g} %): every design runs with it cancelled")
    settings = fit_profile(settings, step)
    if settings.profile_top_rpm is not None:
        say(f"the profile's middle set-point is {settings.profile_top_rpm:g} RPM: what the model set holds")
        rig = replace(rig, settings=settings)
    try:
        check_setpoints_holdable(settings.profile().reference_v(settings.sample_time_s), m.gain,
                                 -settings.u_limit_v, settings.u_limit_v)
    except ValueError as exc:
        raise InputError(f"the identified plant: {exc}") from None
    designer = designer or design_pid
    tuning = first_design(designer, step, settings, say, progress)
    tuning = tune(rig, designer, step, tuning, progress)
    times.update(tuning.design_times_s, total_s=time.perf_counter() - t0)
    return _final_result(rig, probe, step, tuning, times)
