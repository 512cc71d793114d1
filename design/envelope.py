"""The operating envelope: the set-points, step sizes and loads a controller must hold, and its check.

The paper judges a design on three scenarios (0 → 200 RPM, 200 → 400 → 200 RPM, a load step at
200 RPM). A user runs the rig at whatever speed the lab sheet says, so a design is also judged on
an :class:`Envelope`: a set-point range, the smallest and largest step, both directions, from rest
and in motion, and a range of input-referred loads.

Default (:func:`default_envelope`): from 0 up to the speed that *every* plant of the design set
holds with 10 % of actuator headroom under the largest load, y ≤ K·((1 − 0.1)·u_max − load_max),
with steps from 10 RPM up.

:func:`envelope_steps` lays out the steps the check runs (log-spaced sizes, each up and down,
from rest, at the top and in the middle of the range; ``extra`` adds sizes of the caller's, e.g.
drawn at random so that a check uses step sizes no test names). :func:`check_envelope` simulates a
controller on one or many plants over every step from the steady state before it (the exact
sampled loop of :mod:`servotune.kernel.simulate`) and judges each against the targets of
:class:`EnvelopeTargets`:

* overshoot ≤ 2 % (robust corners: 5 %);
* settled into ±2 % of the step by max(2 × the held-input limit, 0.3 s) (robust: 5 ×, 0.6 s), the
  held-input limit being :func:`servotune.design.zoh_limit.zoh_settling_limit` of that plant and step;
* steady-state error ≤ 0.5 % of the set-point + 1 RPM (mean of the last 10 % of the segment).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from servotune.design.metrics import BAND_FRACTION, STEADY_FRACTION, _settled_from
from servotune.design.zoh_limit import zoh_settling_limit
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import JsonObject
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.rig import CE110, Rig
from servotune.kernel.scenarios import DEFAULT_LOAD_V, Scenario
from servotune.kernel.simulate import simulate_closed_loop

ENVELOPE_SCHEMA = 1
HEADROOM_FRACTION = 0.10  # of the actuator range kept free at the top speed under the largest load
STEP_MIN_RPM = 10.0
# Log-spaced step sizes the check always runs (RPM), cut to the envelope; the top itself is added.
STEP_SIZES_RPM = (10.0, 20.0, 50.0, 100.0, 200.0, 400.0, 800.0, 1200.0, 1600.0)
SEGMENT_S = 4.0  # each step is watched this long: the slow corners settle well inside it
# The I neuron's back-calculation gain of an envelope design (servotune.kernel.pidnn): about a
# tenth of the excess over the actuator range is taken back each sample (Tt ≈ 10·Ts); 1 resets
# the neuron at once, which drives it to its far limit behind a large P term on big steps.
TRACKING_GAIN = 0.1


@dataclass(frozen=True)
class Envelope:
    """The operating range a design must hold (RPM at the tacho's 200 RPM per volt, load in volts).

    Parameters
    ----------
    setpoint_min_rpm, setpoint_max_rpm : float
        The set-point range [RPM]; 0 <= min < max.
    step_min_rpm, step_max_rpm : float
        The smallest and largest set-point step [RPM]; the largest is at most the range.
    load_min_v, load_max_v : float
        Input-referred braking load range [V] (0.3 V is the paper's load step).
    headroom_fraction : float
        Fraction of the actuator range a steady state must leave free (what the default top keeps).
    """

    setpoint_min_rpm: float
    setpoint_max_rpm: float
    step_min_rpm: float = STEP_MIN_RPM
    step_max_rpm: float | None = None
    load_min_v: float = 0.0
    load_max_v: float = DEFAULT_LOAD_V
    headroom_fraction: float = HEADROOM_FRACTION

    def __post_init__(self) -> None:
        for name in ("setpoint_min_rpm", "setpoint_max_rpm", "step_min_rpm", "load_min_v", "load_max_v",
                     "headroom_fraction"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if not 0.0 <= self.setpoint_min_rpm < self.setpoint_max_rpm:
            raise ValueError(f"the set-point range must satisfy 0 <= min < max, got "
                             f"{self.setpoint_min_rpm:g}..{self.setpoint_max_rpm:g} RPM")
        span = self.setpoint_max_rpm - self.setpoint_min_rpm
        top = span if self.step_max_rpm is None else self.step_max_rpm
        if not (isinstance(top, (int, float)) and math.isfinite(top)):
            raise ValueError(f"step_max_rpm must be a finite number, got {self.step_max_rpm!r}")
        if not 0.0 < self.step_min_rpm <= top <= span + 1e-9:
            raise ValueError(f"steps must satisfy 0 < smallest <= largest <= the range ({span:g} RPM), got "
                             f"{self.step_min_rpm:g}..{top:g} RPM")
        object.__setattr__(self, "step_max_rpm", float(top))
        if not 0.0 <= self.load_min_v <= self.load_max_v:
            raise ValueError(f"the load range must satisfy 0 <= min <= max, got "
                             f"{self.load_min_v:g}..{self.load_max_v:g} V")
        if not 0.0 <= self.headroom_fraction < 1.0:
            raise ValueError(f"headroom_fraction must be in [0, 1), got {self.headroom_fraction!r}")

    @property
    def top_v(self) -> float:
        return self.setpoint_max_rpm / RPM_PER_VOLT

    @property
    def largest_step_rpm(self) -> float:
        """The largest step [RPM] (``step_max_rpm``, set to the whole range when not given)."""
        return float(self.setpoint_max_rpm - self.setpoint_min_rpm if self.step_max_rpm is None
                     else self.step_max_rpm)

    def to_dict(self) -> dict:
        """The file form (``schema`` 1), as the controller file records it."""
        return {"schema": ENVELOPE_SCHEMA, **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict, where: str = "envelope") -> Envelope:
        """An envelope from its file form; bad content raises :class:`InputError` naming ``where``."""
        if not isinstance(data, dict) or data.get("schema") != ENVELOPE_SCHEMA:
            raise InputError(f"{where}: expected an envelope object with schema {ENVELOPE_SCHEMA}")
        keys = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - keys - {"schema"})
        if unknown:
            raise InputError(f"{where}: unknown envelope field(s) {', '.join(unknown)}")
        try:
            return cls(**{k: v for k, v in data.items() if k != "schema"})
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None


def top_speed_rpm(models: Sequence[FopdtModel], u_max_v: float, load_max_v: float = DEFAULT_LOAD_V,
                  headroom_fraction: float = HEADROOM_FRACTION) -> float:
    """The highest speed every plant of ``models`` holds with ``headroom_fraction`` of the actuator
    free under the load ``load_max_v``: min over K of K·((1 − h)·u_max − load) [RPM].

    Parameters
    ----------
    models : sequence of FopdtModel
        The design set (K > 0).
    u_max_v : float
        The actuator's upper limit [V].
    load_max_v : float
        The largest input-referred braking load [V].
    headroom_fraction : float
        h above.

    Returns
    -------
    float
        The top speed [RPM], rounded down to 10 RPM.
    """
    room_v = (1.0 - headroom_fraction) * u_max_v - load_max_v
    if room_v <= 0.0 or not models or any(m.gain <= 0.0 for m in models):
        raise InputError("no speed can be held with this actuator range, load and headroom")
    top = min(m.gain for m in models) * room_v * RPM_PER_VOLT
    return float(math.floor(top / 10.0) * 10.0)


def default_envelope(models: Sequence[FopdtModel], u_max_v: float = 10.0,
                     load_max_v: float = DEFAULT_LOAD_V) -> Envelope:
    """The whole range the rig can hold for the design set ``models`` (the module docstring).

    Parameters
    ----------
    models : sequence of FopdtModel
        The design set (the nominal model alone, or the robust grid).
    u_max_v : float
        The actuator's upper limit [V].
    load_max_v : float
        The largest input-referred braking load [V].

    Returns
    -------
    Envelope
    """
    return Envelope(0.0, top_speed_rpm(models, u_max_v, load_max_v), load_max_v=load_max_v)


def parse_envelope(text: str, unit: str = "RPM") -> dict:
    """Parse ``--envelope`` text ``MIN:MAX[,step=MIN:MAX][,load=MIN:MAX]`` (output, output, input
    units: RPM, RPM, V on the CE110) into Envelope keyword arguments; ``MAX`` may be ``auto`` (the
    default top for the design set).

    Parameters
    ----------
    text : str
        The option's value, e.g. ``0:1200``, ``0:auto,step=20:800``, ``100:900,load=0:0.5``.
    unit : str
        The output unit the text is in (for the messages; :func:`build_envelope` converts).

    Returns
    -------
    dict
        Keyword arguments (the ``*_rpm`` keys in ``unit``); ``setpoint_max_rpm`` is None for ``auto``.
    """
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise InputError(f"--envelope: give MIN:MAX {unit}, e.g. 0:1200")
    out: dict = {}

    def pair(s: str, what: str, allow_auto: bool = False) -> tuple:
        bits = s.split(":")
        if len(bits) != 2:
            raise InputError(f"--envelope: {what} must be MIN:MAX, got {s!r}")
        vals: list[float | None] = []
        for i, b in enumerate(bits):
            if allow_auto and i == 1 and b.strip() == "auto":
                vals.append(None)
                continue
            try:
                v = float(b)
            except ValueError:
                raise InputError(f"--envelope: {what} must be numbers, got {s!r}") from None
            if not math.isfinite(v):
                raise InputError(f"--envelope: {what} must be finite, got {s!r}")
            vals.append(v)
        return tuple(vals)

    lo, hi = pair(parts[0], "the set-point range", allow_auto=True)
    out["setpoint_min_rpm"], out["setpoint_max_rpm"] = lo, hi
    for p in parts[1:]:
        key, _, value = p.partition("=")
        if key == "step":
            out["step_min_rpm"], out["step_max_rpm"] = pair(value, "step")
        elif key == "load":
            out["load_min_v"], out["load_max_v"] = pair(value, "load")
        else:
            raise InputError(f"--envelope: unknown part {p!r} (expected step=MIN:MAX or load=MIN:MAX)")
    return out


def build_envelope(spec: Mapping | None, models: Sequence[FopdtModel], u_max_v: float,
                   rig: Rig | None = None, u_min_v: float | None = None) -> Envelope:
    """The envelope a design uses: ``spec`` (from :func:`parse_envelope`) completed by the defaults.

    Parameters
    ----------
    spec : dict or None
        Keyword arguments of :class:`Envelope`, in ``rig``'s output unit; None or a missing top:
        :func:`default_envelope`.
    models : sequence of FopdtModel
        The design set, in the design frame (``Rig.to_design``; the CE110's own models).
    u_max_v : float
        The actuator's upper limit [its unit].
    rig : Rig, optional
        The rig ``spec`` is written for (default the CE110, in RPM): the envelope returned is in the
        design frame's RPM (``Rig.design_scale``), where the design layer works.
    u_min_v : float, optional
        The actuator's lower limit: above 0 (a drive that cannot stop), the default bottom is
        what every plant reaches at it.

    Returns
    -------
    Envelope
    """
    rig = CE110 if rig is None else rig
    unit, to_frame = _frame_factor(rig)
    spec = {k: (v * to_frame if k.endswith("_rpm") and v is not None else v) for k, v in dict(spec or {}).items()}
    load_max = spec.get("load_max_v", DEFAULT_LOAD_V)
    top = top_speed_rpm(models, u_max_v, load_max)
    if spec.get("setpoint_max_rpm") is None:
        spec["setpoint_max_rpm"] = top
    elif spec["setpoint_max_rpm"] > top * (1 + 1e-9) + 1e-9:
        raise InputError(f"--envelope: {spec['setpoint_max_rpm'] / to_frame:g} {unit} is above what every plant of "
                         f"the design set holds with {HEADROOM_FRACTION:.0%} headroom under a {load_max:g} "
                         f"{rig.u_unit} load ({top / to_frame:g} {unit})")
    # A drive whose range starts above 0 cannot stop: the bottom is where its lowest command leaves it.
    bottom = 0.0 if not u_min_v or u_min_v <= 0 else math.ceil(max(m.gain for m in models) * u_min_v
                                                                * RPM_PER_VOLT / 10.0) * 10.0
    spec.setdefault("setpoint_min_rpm", bottom)
    try:
        return Envelope(**spec)
    except ValueError as exc:
        message = str(exc)
    if to_frame != 1.0:  # the same check in the user's unit, for a message with the user's numbers
        try:
            Envelope(**{**{k: v / to_frame if k.endswith("_rpm") and v is not None else v for k, v in spec.items()},
                        "step_min_rpm": spec.get("step_min_rpm", STEP_MIN_RPM) / to_frame})
        except ValueError as exc:
            message = str(exc).replace(" RPM", f" {unit}")
    raise InputError(f"--envelope: {message}") from None


def _frame_factor(rig: Rig) -> tuple[str, float]:
    """(the envelope's unit on ``rig``, design-frame RPM per that unit): RPM and 1 on the CE110 and
    on any rig read in converter volts (its design frame is the tacho's, as for the metrics)."""
    if rig.is_ce110 or rig.y_unit == "V":
        return "RPM", 1.0
    return rig.y_unit, RPM_PER_VOLT / rig.design_scale()


def envelope_in_rig_units(data: Any, rig: Rig) -> Any:
    """An envelope object, its check or its table (``to_dict``, ``by_size``) in ``rig``'s output unit.

    The CE110's (and a rig's in converter volts) are returned as they are (RPM). Elsewhere each
    ``*_rpm`` key of the design frame
    becomes ``*_y`` in ``rig.y_unit`` (``setpoint_max_rpm`` → ``setpoint_max_y``), as
    :func:`servotune.kernel.rig.metrics_in_rig_units` does for the scenario metrics; ratios,
    percentages, times and loads do not change.

    Parameters
    ----------
    data : dict, list or value
        What to convert (nested dicts and lists are walked).
    rig : Rig
        The rig.

    Returns
    -------
    dict, list or value
    """
    if rig.is_ce110 or rig.y_unit == "V":
        return data
    _, to_frame = _frame_factor(rig)
    if isinstance(data, list):
        return [envelope_in_rig_units(v, rig) for v in data]
    if not isinstance(data, dict):
        return data
    out: JsonObject = {}
    for key, value in data.items():
        if key.endswith("_rpm") and isinstance(value, (int, float)) and not isinstance(value, bool):
            out[key[:-4] + "_y"] = value / to_frame
        elif key.endswith("_rpm") and value is None:
            out[key[:-4] + "_y"] = None
        elif key in ("models", "corner_models") and isinstance(value, list):  # K back from the frame
            out[key] = [{**m, "K": m["K"] * rig.design_scale()} if isinstance(m, dict) and "K" in m else m
                        for m in value]
        else:
            out[key] = envelope_in_rig_units(value, rig)
    if "setpoint_max_y" in out:
        out["y_unit"] = rig.y_unit
    return out


# ---------------------------------------------------------------------------------------------
# The steps the check runs


@dataclass(frozen=True)
class EnvelopeStep:
    """One set-point step of the check, from the steady state at ``from_rpm``."""

    from_rpm: float
    to_rpm: float
    where: str  # "from rest", "to rest", "at the top", "in motion"

    @property
    def size_rpm(self) -> float:
        return abs(self.to_rpm - self.from_rpm)


def envelope_steps(env: Envelope, extra_sizes_rpm: Sequence[float] = ()) -> list[EnvelopeStep]:
    """The steps of the check: every size of :data:`STEP_SIZES_RPM` inside the envelope's step
    range, its largest step, and ``extra_sizes_rpm``; each up and down, from and to the bottom of
    the range, at its top, and centred in it.

    Parameters
    ----------
    env : Envelope
    extra_sizes_rpm : sequence of float
        More step sizes [RPM] (cut to the envelope's step range).

    Returns
    -------
    list of EnvelopeStep
        Distinct steps, smallest first.
    """
    lo, hi = env.setpoint_min_rpm, env.setpoint_max_rpm
    largest = env.largest_step_rpm
    sizes = {s for s in STEP_SIZES_RPM if env.step_min_rpm <= s <= largest}
    sizes |= {float(env.step_min_rpm), largest}
    sizes |= {float(s) for s in extra_sizes_rpm if env.step_min_rpm <= s <= largest}
    out: list[EnvelopeStep] = []
    seen = set()

    def add(a: float, b: float, where: str) -> None:
        a, b = round(a, 6), round(b, 6)
        if (a, b) not in seen and lo - 1e-9 <= min(a, b) and max(a, b) <= hi + 1e-9 and a != b:
            seen.add((a, b))
            out.append(EnvelopeStep(a, b, where))

    for s in sorted(sizes):
        add(lo, lo + s, "from rest" if lo == 0.0 else "from the bottom")
        add(lo + s, lo, "to rest" if lo == 0.0 else "to the bottom")
        add(hi - s, hi, "at the top")
        add(hi, hi - s, "at the top")
        mid = 0.5 * (lo + hi)
        add(mid - 0.5 * s, mid + 0.5 * s, "in motion")
        add(mid + 0.5 * s, mid - 0.5 * s, "in motion")
    return out


# ---------------------------------------------------------------------------------------------
# The check


@dataclass(frozen=True)
class EnvelopeTargets:
    """What every step must meet (defaults: the nominal targets; :meth:`robust` for the corners)."""

    overshoot_percent: float = 2.0
    limit_ratio: float = 2.0
    settle_floor_s: float = 0.3
    sse_fraction: float = 0.005
    sse_rpm: float = 1.0

    @classmethod
    def robust(cls) -> EnvelopeTargets:
        return cls(overshoot_percent=5.0, limit_ratio=5.0, settle_floor_s=0.6)

    def settle_by_s(self, limit_s: float) -> float:
        return max(self.limit_ratio * limit_s, self.settle_floor_s)

    def sse_allowed_rpm(self, setpoint_rpm: float) -> float:
        return self.sse_fraction * abs(setpoint_rpm) + self.sse_rpm


@dataclass(frozen=True)
class StepResult:
    """One step on one plant: its figures and whether each target holds."""

    model_index: int
    from_rpm: float
    to_rpm: float
    where: str
    overshoot_percent: float
    settling_time_s: float | None
    limit_s: float | None  # the held-input limit; None if the step cannot be held
    settle_by_s: float | None
    steady_state_error_rpm: float
    sse_allowed_rpm: float
    ok_overshoot: bool
    ok_settling: bool
    ok_sse: bool

    @property
    def ok(self) -> bool:
        return self.ok_overshoot and self.ok_settling and self.ok_sse

    @property
    def settle_ratio(self) -> float | None:
        """Settling time over the time allowed (≤ 1 meets the target); None if it never settles."""
        if self.settling_time_s is None or not self.settle_by_s:
            return None
        return self.settling_time_s / self.settle_by_s


@dataclass(frozen=True)
class EnvelopeCheck:
    """Every step of the check on every plant, with the worst figures."""

    envelope: Envelope
    targets: EnvelopeTargets
    models: tuple
    steps: tuple = field(repr=False)

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.steps)

    @property
    def failures(self) -> list[StepResult]:
        return [s for s in self.steps if not s.ok]

    def worst(self) -> dict:
        """Worst overshoot [%], settling over allowed, |sse| over allowed, and the count of misses."""
        ratios = [s.settle_ratio if s.settle_ratio is not None else math.inf for s in self.steps]
        return {
            "overshoot_percent": max(s.overshoot_percent for s in self.steps),
            "settle_over_allowed": max(ratios),
            "sse_over_allowed": max(abs(s.steady_state_error_rpm) / s.sse_allowed_rpm for s in self.steps),
            "steps": len(self.steps),
            "misses": len(self.failures),
        }

    def by_size(self) -> list[dict]:
        """One row per step size: the worst of each figure over directions, positions and plants."""
        rows: dict[float, dict] = {}
        for s in self.steps:
            size = round(abs(s.to_rpm - s.from_rpm), 6)
            row = rows.setdefault(size, {"step_rpm": size, "overshoot_percent": 0.0, "settle_over_allowed": 0.0,
                                         "sse_over_allowed": 0.0, "worst_settling_s": 0.0, "ok": True})
            row["overshoot_percent"] = max(row["overshoot_percent"], s.overshoot_percent)
            ratio = s.settle_ratio if s.settle_ratio is not None else math.inf
            if ratio >= row["settle_over_allowed"]:
                row["settle_over_allowed"] = ratio
                row["worst_settling_s"] = s.settling_time_s if s.settling_time_s is not None else math.inf
                row["settle_by_s"] = s.settle_by_s
            row["sse_over_allowed"] = max(row["sse_over_allowed"], abs(s.steady_state_error_rpm) / s.sse_allowed_rpm)
            row["ok"] = row["ok"] and s.ok
        return [rows[k] for k in sorted(rows)]

    def to_dict(self) -> dict:
        return {"envelope": self.envelope.to_dict(), "targets": asdict(self.targets), "ok": self.ok,
                "worst": self.worst(), "by_size": self.by_size(),
                "models": [m.to_dict() for m in self.models],
                "failures": [asdict(s) for s in self.failures[:20]]}


@functools.lru_cache(maxsize=4096)
def _limit_s(gain: float, t_s: float, l_s: float, from_v: float, to_v: float, band_v: float, ts: float,
             u_min_v: float, u_max_v: float) -> float | None:
    try:
        return zoh_settling_limit(FopdtModel(gain, t_s, l_s), from_v, to_v, band_v, ts, u_min_v, u_max_v).time_s
    except ValueError:
        return None


def held_input_limit_s(model: FopdtModel, from_rpm: float, to_rpm: float, sample_time_s: float,
                       u_min_v: float, u_max_v: float) -> float | None:
    """The held-input limit of one step into ±2 % (cached): :func:`zoh_settling_limit`'s time, or
    None if no input in range settles it."""
    band_v = BAND_FRACTION * abs(to_rpm - from_rpm) / RPM_PER_VOLT
    return _limit_s(model.gain, model.time_constant_s, model.dead_time_s, from_rpm / RPM_PER_VOLT,
                    to_rpm / RPM_PER_VOLT, band_v, sample_time_s, u_min_v, u_max_v)


def _judge_one(i: int, step: EnvelopeStep, t: np.ndarray, y_v: np.ndarray, model: FopdtModel,
               targets: EnvelopeTargets, sample_time_s: float, u_min_v: float, u_max_v: float) -> StepResult:
    to_v, from_v = step.to_rpm / RPM_PER_VOLT, step.from_rpm / RPM_PER_VOLT
    size_v = abs(to_v - from_v)
    direction = math.copysign(1.0, to_v - from_v)
    overshoot = max(0.0, float(np.max(direction * (y_v - to_v)))) / size_v * 100.0
    # The definitions of servotune.design.metrics: the ±2 % band held to the end, the last 10 % mean.
    settle = _settled_from(t, np.abs(y_v - to_v) <= BAND_FRACTION * size_v, float(t[0]))
    n_tail = max(1, int(math.ceil(STEADY_FRACTION * t.size)))
    sse = float(np.mean(to_v - y_v[-n_tail:]) * RPM_PER_VOLT)
    limit = held_input_limit_s(model, step.from_rpm, step.to_rpm, sample_time_s, u_min_v, u_max_v)
    settle_by = None if limit is None else targets.settle_by_s(limit)
    allowed = targets.sse_allowed_rpm(step.to_rpm)
    return StepResult(i, step.from_rpm, step.to_rpm, step.where, overshoot, settle, limit, settle_by, sse, allowed,
                      overshoot <= targets.overshoot_percent + 1e-9,
                      settle is not None and settle_by is not None and settle <= settle_by + 1e-9,
                      abs(sse) <= allowed)


def check_envelope(controller, models: FopdtModel | Sequence[FopdtModel], env: Envelope,
                   targets: EnvelopeTargets = EnvelopeTargets(), extra_sizes_rpm: Sequence[float] = (),
                   u_min_v: float | None = None, u_max_v: float | None = None,
                   segment_s: float = SEGMENT_S) -> EnvelopeCheck:
    """Simulate ``controller`` over every step of :func:`envelope_steps` on every plant and judge it.

    Each step starts from the steady state at its ``from_rpm`` (plant and controller at rest
    there, :func:`servotune.kernel.simulate.simulate_closed_loop`'s ``initial_output_v``), so a
    controller that cannot hold that speed shows it as a steady-state error.

    Parameters
    ----------
    controller : step-contract controller
        Any controller of :mod:`servotune.kernel.contract`.
    models : FopdtModel or sequence of FopdtModel
        The plants (e.g. the nominal model, or the eight corners of the robust box).
    env : Envelope
    targets : EnvelopeTargets
        The targets each step is held to.
    extra_sizes_rpm : sequence of float
        More step sizes for :func:`envelope_steps`.
    u_min_v, u_max_v : float, optional
        Actuator range [V]; default the controller's.
    segment_s : float
        How long each step is watched [s].

    Returns
    -------
    EnvelopeCheck
    """
    plants = [models] if isinstance(models, FopdtModel) else list(models)
    lo = controller.u_min_v if u_min_v is None else u_min_v
    hi = controller.u_max_v if u_max_v is None else u_max_v
    ts = controller.sample_time_s
    results = []
    for step in envelope_steps(env, extra_sizes_rpm):
        scenario = Scenario("envelope", segment_s, ((0.0, step.to_rpm),))
        res = simulate_closed_loop(controller, plants, scenario, u_min_v=lo, u_max_v=hi,
                                   initial_output_v=step.from_rpm / RPM_PER_VOLT)
        y = np.atleast_2d(res.y_v)
        for i, m in enumerate(plants):
            results.append(_judge_one(i, step, res.t_s, y[i], m, targets, ts, lo, hi))
    return EnvelopeCheck(env, targets, tuple(plants), tuple(results))


def box_corners(model: FopdtModel, spreads: dict | None = None) -> list[FopdtModel]:
    """The eight corners of the K, T, L box around ``model`` (default ±20 %, ±20 %, ±30 %).

    Parameters
    ----------
    model : FopdtModel
    spreads : dict, optional
        {"K": 0.2, "T": 0.2, "L": 0.3} (any subset).

    Returns
    -------
    list of FopdtModel
    """
    s = {"K": 0.2, "T": 0.2, "L": 0.3, **(spreads or {})}
    return [FopdtModel(model.gain * (1 + a * s["K"]), model.time_constant_s * (1 + b * s["T"]),
                       model.dead_time_s * (1 + c * s["L"]))
            for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]


def parse_steps(text: str) -> list[tuple[float, float]]:
    """Parse a step list ``FROM:TO,FROM:TO,…`` [RPM] (``--steps 0:50,50:800``).

    Parameters
    ----------
    text : str

    Returns
    -------
    list of (float, float)
        (from_rpm, to_rpm) pairs, each a real step.
    """
    out = []
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        bits = part.split(":")
        try:
            a, b = (float(x) for x in bits) if len(bits) == 2 else (math.nan, math.nan)
        except ValueError:
            a = b = math.nan
        if not (math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"--steps: each step must be FROM:TO in RPM, got {part!r}")
        if a == b:
            raise InputError(f"--steps: {part!r} is a step of size zero")
        out.append((a, b))
    if not out:
        raise InputError("--steps: give at least one FROM:TO step, e.g. 0:50,50:800")
    return out


def simulate_steps(controller, model: FopdtModel, steps: Sequence[tuple[float, float]],
                   targets: EnvelopeTargets = EnvelopeTargets(), segment_s: float = SEGMENT_S,
                   plant=None) -> list[StepResult]:
    """Each (from, to) step [RPM] from the steady state at ``from``, judged against ``targets``.

    Parameters
    ----------
    controller : step-contract controller
    model : FopdtModel
    steps : sequence of (float, float)
        (from_rpm, to_rpm) pairs.
    targets : EnvelopeTargets
    segment_s : float
        How long each step is watched [s].
    plant : optional
        What is simulated (a physical motor, a P2D: :mod:`servotune.kernel.plant`); default ``model``.
        The held-input limit is always ``model``'s.

    Returns
    -------
    list of StepResult
    """
    out = []
    lo, hi, ts = controller.u_min_v, controller.u_max_v, controller.sample_time_s
    for a, b in steps:
        scenario = Scenario("steps", segment_s, ((0.0, b),))
        res = simulate_closed_loop(controller, model if plant is None else plant, scenario, u_min_v=lo, u_max_v=hi,
                                   initial_output_v=a / RPM_PER_VOLT)
        out.append(_judge_one(0, EnvelopeStep(a, b, "given"), res.t_s, res.y_v, model, targets, ts, lo, hi))
    return out
