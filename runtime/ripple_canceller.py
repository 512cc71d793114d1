"""Commutator-ripple cancelling in the loop: W on the shaft angle's harmonic, by RLS (numpy only).

A DC tacho's ripple is a function of the shaft angle θ: y = g·ω·(1 + a·sin(p·θ + φ)) through
the tacho's filter. Sampled at fs it folds to |p·n/60 − m·fs|, which at some speeds is a few
hertz, inside the loop's band: the loop then follows the folded ripple and the true speed
oscillates (``bench/motor.py`` prints it). No fixed filter removes it, because the folded
frequency sweeps 0..fs/2 as the speed changes; but the angle is known to the controller, up to a
constant, as the integral of the measured speed. This is Widrow's adaptive noise cancelling with a
synthesised reference (Widrow et al., Proc. IEEE 63(12), 1975): the ripple at each sample is

    r̂ = Im(W · y · H(p·ω) · exp(j·p·θ̂)),

the speed y times the tacho filter's response H at the ripple's own frequency times the angle's
harmonic, with one complex weight W (the ripple fraction and its phase). The reference is
computed at the sampling instants, so it folds exactly as the ripple does. The controller is
given y − r̂. Each choice below was made because its alternative failed on random motors
(``docs/guide/physical-motor.md``):

- **The fit's error is not the loop's output.** In closed loop the measured speed holds the
  loop's own answer to the ripple; a fit on it is biased by the loop's sensitivity (whose phase
  passes 90° inside the band, where an LMS diverges). The canceller runs the controller file's
  FOPDT on the controller's command and fits the measurement minus that prediction: what the
  loop did is in both and cancels, the ripple is left.
- **On first differences**, because what the FOPDT misses (a dead band, a K error) is slow; and
  samples of a fast transient of the model are weighted down (a model error shows there).
- **Recursive least squares** with directional forgetting (:func:`_rls_step`).
- **The angle** θ̂ is the integral of the speed with the ripple cancelled (integrated raw, the
  folded ripple swings the angle's phase), plus τ·ω (the tacho filter's lag undone), τ the
  ``tacho_filter_s``.
- **Faded out near the 0 Hz fold** (:func:`_fade`), where the ripple's phase cannot be seen.

|W| is kept below ``max_fraction`` (a guard: a weight that runs away would inject a sinusoid
into the loop). The canceller only changes what the controller reads: the loop's guard and its
0 V on any fault are the runtime's, as without it.
"""

from __future__ import annotations

import cmath
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

from servotune.kernel.contract import FloatOrArray, InnerRange, RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import object_with_keys
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.motor import apparent_frequency_hz
from servotune.kernel.plant import FopdtPlant, PlantState

RIPPLE_KEYS = ("pulses_per_rev", "adapt_s", "tacho_filter_s", "max_fraction", "rpm_per_volt", "model")
# The RLS's covariance at the start and at most [1/V²]: W's prior spread, a ripple fraction of
# about 1/(y·√P_MAX) at y volts of speed; the data of a few samples outweigh it.
P_MAX = 100.0
# The share of y² below which the differenced reference's power counts as telling little: a
# ripple folded below about 2 Hz (4·sin²(π·f·Ts) = 0.02).
POWER_FLOOR = 0.02
# The estimate fades out where the ripple folds below about FADE_HZ (see _fade), and P grows back
# to P_MAX within RELEARN_S there.
FADE_HZ = 0.5
RELEARN_S = 0.5
# How much of the model's own change over a sample a model error may put into the error (a
# corner of the autotune's box is 10 % off in K and T, 20 % in L: this much keeps the canceller
# from learning their first step as ripple, measured on random motor 4's first design).
MISMATCH = 1.0


def at_fold(speed_rpm: float, pulses_per_rev: int, sample_time_s: float) -> bool:
    """Whether the ripple at ``speed_rpm`` folds below 2·FADE_HZ, where the canceller fades out.

    There the sampled ripple is all but a constant, whose phase no canceller can tell: the loop
    settles within the folded ripple's amplitude of the set-point (where it crosses zero), and a
    step to or from such a speed can move the true speed by up to that amplitude.

    Parameters
    ----------
    speed_rpm : float
    pulses_per_rev : int
    sample_time_s : float

    Returns
    -------
    bool
    """
    return abs(speed_rpm) > 0.0 and apparent_frequency_hz(speed_rpm, pulses_per_rev, sample_time_s) < 2.0 * FADE_HZ


def _fade(advance_rad: float, sample_time_s: float) -> float:
    """s²/(s² + s₀²), s = 4·sin²(Δ/2) of the harmonic's advance Δ over a sample, s₀ the same at FADE_HZ.

    (Squared, so that the fade is sharp: 0.5 at FADE_HZ, 0.94 at twice it, 0.06 at half.)

    At a speed where the ripple folds to exactly 0 Hz it is a constant in the samples: no
    canceller can tell its phase, and a loop given a fixed estimate there has an equilibrium that
    is unstable for half of the phases (the true speed moves by the estimate's error, the shaft's
    phase slips with it, the error grows; it settles where the estimate and the ripple agree with
    the phase mirrored, which then doubles the ripple once the speed moves on). Faded out, the
    loop settles where the folded ripple crosses zero, and the angle stays the shaft's.
    """
    s = (4.0 * math.sin(0.5 * advance_rad) ** 2) ** 2
    s0 = (4.0 * math.sin(math.pi * FADE_HZ * sample_time_s) ** 2) ** 2
    return s / (s + s0)


@dataclass(frozen=True)
class RippleCanceller:
    """The ripple model and its adaptation.

    Parameters
    ----------
    pulses_per_rev : int
        p, ripple periods per revolution (``servotune.sysid.ripple.record_ripple`` names it).
    model : FopdtModel
        The plant the LMS's error is taken against (the controller file's model).
    adapt_s : float
        Time constant of the weight's adaptation [s].
    tacho_filter_s : float
        The tacho's first-order filter τ [s] (0: none modelled).
    max_fraction : float
        Largest |W|, the ripple fraction cancelled at most.
    rpm_per_volt : float
        Tacho scale [RPM per V] (the angle is the integral of the speed).
    """

    pulses_per_rev: int
    model: FopdtModel
    adapt_s: float = 1.0
    tacho_filter_s: float = 0.0
    max_fraction: float = 0.05
    rpm_per_volt: float = RPM_PER_VOLT

    def __post_init__(self) -> None:
        p = self.pulses_per_rev
        if isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= 64:
            raise ValueError(f"ripple pulses_per_rev must be a whole number in [1, 64], got {p!r}")
        if not isinstance(self.model, FopdtModel):
            raise ValueError("ripple model must be an FOPDT (K, T, L)")
        for name, lo, hi in (("adapt_s", 0.05, 600.0), ("tacho_filter_s", 0.0, 1.0), ("max_fraction", 0.0, 0.5),
                             ("rpm_per_volt", 1e-3, 1e6)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"ripple {name} must be a number in [{lo:g}, {hi:g}], got {v!r}")

    def to_dict(self) -> dict:
        """The ``ripple`` object of a controller file's ``compensation``."""
        return {"pulses_per_rev": self.pulses_per_rev, "adapt_s": self.adapt_s, "tacho_filter_s": self.tacho_filter_s,
                "max_fraction": self.max_fraction, "rpm_per_volt": self.rpm_per_volt, "model": self.model.to_dict()}

    @classmethod
    def from_dict(cls, data: object, where: str = "controller") -> RippleCanceller:
        """Read a ``ripple`` object (``InputError`` naming ``where`` when invalid).

        Parameters
        ----------
        data : object
            The JSON value.
        where : str
            The file named in errors.

        Returns
        -------
        RippleCanceller
        """
        data = object_with_keys(data, ("pulses_per_rev", "model"), RIPPLE_KEYS, "'compensation.ripple'", where)
        try:
            model = FopdtModel.from_dict(data["model"])
            p = data["pulses_per_rev"]
            if isinstance(p, float) and p.is_integer():
                p = int(p)
            return cls(p, model, **{k: data[k] for k in RIPPLE_KEYS[1:-1] if k in data})
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise InputError(f"{where}: 'compensation.ripple': {exc}") from None


class RippleState(NamedTuple):
    """The inner controller's state, the angle and the speed (ripple cancelled) at the last sample, the weight,
    the model's state and the last differences."""

    inner: object  # the inner controller's own state, opaque here
    angle_rad: float
    last_y_v: float
    weight: complex
    model: PlantState
    last_error_v: float
    last_reference: complex
    p: tuple  # the RLS covariance (P00, P01, P11) [1/V²]


@dataclass(frozen=True)
class RippleCancelledController(InnerRange):
    """A controller on the step contract that reads the measurement with its ripple cancelled.

    Parameters
    ----------
    inner : RangedController
        Any controller with ``initial_state``, ``step``, ``sample_time_s``, ``u_min_v``, ``u_max_v``.
    canceller : RippleCanceller
    """

    inner: RangedController
    canceller: RippleCanceller

    @functools.cached_property
    def _plant(self) -> FopdtPlant:
        return FopdtPlant(self.canceller.model, self.sample_time_s)

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> RippleState:
        """The inner controller's bumpless state; the weight 0, the model settled at ``u``."""
        return RippleState(self.inner.initial_state(r, y, u), 0.0, float(y), 0j,
                           self._plant.initial_state(float(u)), 0.0, 0j, (P_MAX, 0.0, P_MAX))

    def reference(self, y_v: float, angle_rad: float) -> complex:
        """y·H(p·ω)·exp(j·p·θ): the regressor whose imaginary part, times W, is the ripple [V]."""
        c = self.canceller
        p = c.pulses_per_rev
        w = y_v * c.rpm_per_volt * (2.0 * math.pi / 60.0)  # rad/s
        h = 1.0 / complex(1.0, p * w * c.tacho_filter_s)  # signed: backwards, the harmonic turns the other way
        return y_v * h * cmath.exp(1j * p * (angle_rad + c.tacho_filter_s * w))

    def step(self, state: RippleState, r: FloatOrArray, y: FloatOrArray) -> tuple[float, RippleState]:
        """Cancel, step the inner controller on y − r̂, adapt W, advance the model and the angle."""
        c = self.canceller
        ts = self.sample_time_s
        y = float(y)
        # The angle at this instant: the trapezoidal integral of the speed with its ripple
        # cancelled (the sampled ripple is folded to a low frequency, and integrated raw it would
        # swing the angle's phase by p·a·n/f_folded), predicted with the last speed, then corrected.
        scale = 0.5 * ts * c.rpm_per_volt * (2.0 * math.pi / 60.0)
        angle = state.angle_rad + 2.0 * scale * state.last_y_v
        fade = _fade(c.pulses_per_rev * (angle - state.angle_rad), ts)
        ripple = (state.weight * self.reference(y, angle)).imag * fade
        angle = state.angle_rad + scale * (state.last_y_v + y - ripple)
        fade = _fade(c.pulses_per_rev * (angle - state.angle_rad), ts)
        angle = math.fmod(angle, 2.0 * math.pi)  # p is whole
        ref = self.reference(y, angle)
        ripple = (state.weight * ref).imag * fade
        u, inner = self.inner.step(state.inner, r, y - ripple)
        u = min(max(float(u), self.inner.u_min_v), self.inner.u_max_v)
        plant = self._plant
        error = y - plant.output_v(state.model)  # the ripple, plus what the FOPDT misses (slow)
        d_ref = ref - state.last_reference
        d_err = (error - state.last_error_v) - (state.weight * d_ref).imag
        # A transient of the model's own (the speed changing fast) holds what the FOPDT misses of
        # it (a K, T or L a little off, friction), which can dwarf the ripple: such samples are
        # weighted down in proportion, (|Δz|·max_fraction)² against (MISMATCH·|Δŷ|)².
        next_model = plant.step(state.model, u)
        d_model = plant.output_v(next_model) - plant.output_v(state.model)
        ripple_size = c.max_fraction * abs(d_ref)
        trust = math.sqrt(ripple_size ** 2 / (ripple_size ** 2 + (MISMATCH * d_model) ** 2 + 1e-30))
        weight, p = _rls_step(state.weight, state.p, d_ref * trust, d_err * trust, y, fade, ts / c.adapt_s, ts)
        if abs(weight) > c.max_fraction:
            weight *= c.max_fraction / abs(weight)
        return u, RippleState(inner, angle, y - ripple, weight, next_model, error, ref, p)


def _rls_step(weight: complex, p: tuple, d_ref: complex, d_err: float, y_v: float, fade: float,
              forget: float, sample_time_s: float) -> tuple[complex, tuple]:
    """One recursive-least-squares step of W on d_err ≈ Im(W·Δz) = Re(W)·Im(Δz) + Im(W)·Re(Δz).

    It learns W within a few samples of the first informative ones (on the way up from rest),
    where an LMS would take adapt_s. It forgets (``forget`` = Ts/adapt_s) in proportion to how
    much the sample tells (|Δz|² against POWER_FLOOR·y²) and only along the direction it informs
    (directional forgetting, Hägglund): at a ripple folded to exactly fs/2 the harmonic only
    alternates in sign and tells one component of W, and uniform forgetting would wind P up in
    the other until the first transient threw W there. Where the ripple folds to near 0 Hz
    (``fade`` → 0) the shaft's phase against the angle is not seen and slips (the loop locks the
    folded ripple's zero crossing): P grows back towards P_MAX within RELEARN_S, so that W is
    learnt again once the fold moves away.
    """
    f0, f1 = d_ref.imag, d_ref.real
    told = f0 * f0 + f1 * f1
    lam = 1.0 - forget * told / (told + POWER_FLOOR * (y_v * y_v + 0.01))
    p00, p01, p11 = p
    g0, g1 = p00 * f0 + p01 * f1, p01 * f0 + p11 * f1
    den = lam + f0 * g0 + f1 * g1
    k0, k1 = g0 / den, g1 / den
    weight = weight + complex(k0 * d_err, k1 * d_err)
    p00, p01, p11 = p00 - k0 * g0, p01 - k0 * g1, p11 - k1 * g1
    h0, h1 = p00 * f0 + p01 * f1, p01 * f0 + p11 * f1
    seen = f0 * h0 + f1 * h1
    if seen > 1e-30:
        extra = (1.0 / lam - 1.0) / seen
        p00, p01, p11 = p00 + extra * h0 * h0, p01 + extra * h0 * h1, p11 + extra * h1 * h1
    grow = (1.0 - fade) * P_MAX * sample_time_s / RELEARN_S
    p00, p11 = p00 + grow, p11 + grow
    trace = p00 + p11
    if trace > 2.0 * P_MAX:
        p00, p01, p11 = (v * 2.0 * P_MAX / trace for v in (p00, p01, p11))
    return weight, (p00, p01, p11)
