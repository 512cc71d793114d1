"""A physical CE110 servo: armature, mechanics with friction, drive, tacho and converters (numpy only).

The FOPDT of the paper is what a step between two moving levels sees of this plant. The plant
itself is, from the card's output to its input:

- **DAC**: the command is quantised to ``dac_bits`` over ±``dac_range_v`` and held for one sample.
- **Drive**: armature voltage v = clip(drive_gain·(u + drive_offset_v), ±drive_limit_v), reaching
  the armature ``drive_delay_s`` later (the amplifier and the card's conversion latency).
- **Armature**: L·di/dt = v − R·i − c·ω (c is both the torque and the back-EMF constant).
- **Mechanics**: J·dω/dt = c·i − b·ω − τ_f, where the friction τ_f is Coulomb (c·V_c/R, against
  the motion) while moving; at rest the shaft sticks while |c·i| <= c·V_s/R (static friction).
  Friction is given as the drive voltages V_c and V_s whose stall torque equals it, the units in
  which it shows on the static curve: the dead band of the moving speed is ±V_c.
- **Tacho**: y = g·ω·(1 + a·sin(p·θ)), ``ripple_fraction`` a at ``ripple_pulses_per_rev`` p,
  through a first-order filter ``tacho_filter_s``; then sensor noise (the caller's) and an ADC
  quantising to ``adc_bits`` over ±``adc_range_v``.

Integration: within each sample the armature and mechanics are integrated on ``substeps`` equal
sub-steps by their exact discretisation (a 2×2 matrix exponential, computed once), with the
friction torque constant over a sub-step and a stop detected when the speed would change sign;
the tacho filter is integrated exactly on each sub-step. The load (an input-referred voltage, the
simulators' convention) is added to the drive voltage.

What a model-based stage can use of it is :func:`small_signal_fopdt` (or :func:`small_signal_p2d`):
the linear plant while moving, the armature lag and the tacho filter folded into its dead time
(the P2D keeps the larger of them as its second lag). The friction with sticking is not
differentiable: the motor serves simulation and verification, not the CasADi NLP (see ``docs/guide/physical-motor.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from servotune.kernel.model import RPM_PER_VOLT, FopdtModel, P2dModel
from servotune.kernel.plant import expm

__all__ = ["DEFAULT_MOTOR", "MOTOR_KIND", "Ce110Motor", "MotorPlant", "MotorState", "apparent_frequency_hz",
           "motor_for", "motor_with_ripple", "random_motor", "small_signal_fopdt", "small_signal_p2d"]

MOTOR_KIND = "ce110-motor"
# The tacho: 1 V per 200 RPM, as volts per rad/s.
TACHO_V_PER_RAD_S = 60.0 / (2.0 * math.pi) / RPM_PER_VOLT


@dataclass(frozen=True)
class Ce110Motor:
    """The physical parameters of a CE110 servo (SI units, friction as drive volts).

    Parameters
    ----------
    resistance_ohm, inductance_h : float
        Armature R [Ω] and L [H].
    torque_constant_nm_per_a : float
        c: torque per ampere [N·m/A], equal to the back-EMF constant [V·s/rad].
    inertia_kg_m2 : float
        J, motor and load disc [kg·m²].
    viscous_friction_nm_s : float
        b [N·m·s/rad].
    coulomb_friction_v, static_friction_v : float
        V_c <= V_s [V]: the friction torques as the drive voltages whose stall torque equals them.
    drive_gain : float
        Armature volts per command volt.
    drive_offset_v : float
        Offset added to the command at the drive's input [V].
    drive_limit_v : float
        Armature voltage saturation ± [V].
    drive_delay_s : float
        Transport delay from the command to the armature [s].
    tacho_gain_v_per_rad_s : float
        g [V per rad/s] (the CE110's 1 V = 200 RPM by default).
    tacho_filter_s : float
        Time constant of the tacho's first-order filter [s], 0 for none.
    ripple_fraction : float
        Commutator ripple a, as a fraction of the speed signal.
    ripple_pulses_per_rev : int
        p, ripple periods per revolution.
    adc_bits, dac_bits : int
        Converter resolutions (0: no quantisation).
    adc_range_v, dac_range_v : float
        Converter ranges ± [V].
    """

    resistance_ohm: float = 5.0
    inductance_h: float = 2e-3
    torque_constant_nm_per_a: float = 0.04
    inertia_kg_m2: float = 1.7850e-4
    viscous_friction_nm_s: float = 8.34e-5
    coulomb_friction_v: float = 0.0
    static_friction_v: float = 0.0
    drive_gain: float = 1.0
    drive_offset_v: float = 0.0
    drive_limit_v: float = 10.0
    drive_delay_s: float = 0.0
    tacho_gain_v_per_rad_s: float = TACHO_V_PER_RAD_S
    tacho_filter_s: float = 0.0
    ripple_fraction: float = 0.0
    ripple_pulses_per_rev: int = 12
    adc_bits: int = 16
    adc_range_v: float = 10.0
    dac_bits: int = 16
    dac_range_v: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        positive = ("resistance_ohm", "inductance_h", "torque_constant_nm_per_a", "inertia_kg_m2", "drive_gain",
                    "drive_limit_v", "tacho_gain_v_per_rad_s", "adc_range_v", "dac_range_v")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("viscous_friction_nm_s", "coulomb_friction_v", "drive_delay_s", "tacho_filter_s",
                     "ripple_fraction"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.static_friction_v < self.coulomb_friction_v:
            raise ValueError(f"static_friction_v ({self.static_friction_v}) must be >= coulomb_friction_v "
                             f"({self.coulomb_friction_v}): breaking away takes at least the sliding friction")
        if self.coulomb_friction_v >= self.drive_limit_v:
            raise ValueError("coulomb_friction_v must be below drive_limit_v (else the motor never turns)")
        if self.ripple_fraction >= 1.0:
            raise ValueError(f"ripple_fraction must be < 1, got {self.ripple_fraction}")
        for name in ("ripple_pulses_per_rev", "adc_bits", "dac_bits"):
            value = getattr(self, name)
            if value != int(value) or not 0 <= value <= 32:
                raise ValueError(f"{name} must be a whole number in [0, 32], got {value}")

    def to_dict(self) -> dict:
        """The parameters as the ``motor`` object of a model file."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict) -> Ce110Motor:
        """Read a ``motor`` object; absent keys take the defaults, unknown keys are an error.

        Parameters
        ----------
        data : dict
            Parameter name -> JSON number.

        Returns
        -------
        Ce110Motor

        Raises
        ------
        ValueError
            An unknown key, a value that is not a number, or parameters out of range.
        """
        if not isinstance(data, dict):
            raise ValueError("'motor' must be an object of parameters")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown motor parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        for key, value in data.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"motor parameter {key!r} must be a JSON number, got {value!r}")
        values: dict = {k: (int(v) if k in ("ripple_pulses_per_rev", "adc_bits", "dac_bits") and float(v).is_integer()
                            else float(v)) for k, v in data.items()}
        return cls(**values)

    @property
    def moving_gain(self) -> float:
        """K: tacho volts per command volt while moving (the static curve's slope) [V/V]."""
        c, r = self.torque_constant_nm_per_a, self.resistance_ohm
        return self.tacho_gain_v_per_rad_s * self.drive_gain * (c / r) / (self.viscous_friction_nm_s + c * c / r)

    def dead_band_v(self) -> tuple[float, float]:
        """The command [V] at which the moving speed's static curve crosses zero, (down, up).

        Returns
        -------
        tuple of float
            (−V_c/g_d − offset, V_c/g_d − offset): the dead band of the command, per direction.
        """
        vc = self.coulomb_friction_v / self.drive_gain
        return (-vc - self.drive_offset_v, vc - self.drive_offset_v)

    def steady_speed_v(self, u_v: float) -> float:
        """The settled tacho output [V] at the constant command ``u_v`` on the moving branch (0 in the band).

        Parameters
        ----------
        u_v : float
            Command [V] (quantised by the DAC as the plant would).

        Returns
        -------
        float
            g·ω in steady state, no ripple.
        """
        v = self._drive_voltage(_quantise(u_v, self.dac_bits, self.dac_range_v))
        if abs(v) <= self.coulomb_friction_v:
            return 0.0
        c, r = self.torque_constant_nm_per_a, self.resistance_ohm
        w = (c / r) * (v - math.copysign(self.coulomb_friction_v, v)) / (self.viscous_friction_nm_s + c * c / r)
        return self.tacho_gain_v_per_rad_s * w

    def _drive_voltage(self, u_v: float) -> float:
        v = self.drive_gain * (u_v + self.drive_offset_v)
        return min(max(v, -self.drive_limit_v), self.drive_limit_v)

    def poles_s(self) -> tuple[float, float]:
        """The armature-and-mechanics time constants while moving, (slow, fast) [s].

        Returns
        -------
        tuple of float
            −1/λ for the two real eigenvalues λ of the linear electromechanical system.
        """
        eig = np.linalg.eigvals(_system_matrix(self))
        if np.any(np.abs(eig.imag) > 1e-9 * np.abs(eig.real).max()):
            raise ValueError("the electromechanical poles are complex (an underdamped motor)")
        taus = sorted((-1.0 / float(e.real) for e in eig), reverse=True)
        return taus[0], taus[1]


def motor_for(gain: float = 0.946, time_constant_s: float = 0.4425, **parameters) -> Ce110Motor:
    """A motor whose inertia and viscous friction give the moving gain K and slow time constant T.

    Parameters
    ----------
    gain : float
        K [tacho V per command V] while moving.
    time_constant_s : float
        T, the slow electromechanical time constant [s] (the tacho filter is extra).
    **parameters
        Any other :class:`Ce110Motor` parameter.

    Returns
    -------
    Ce110Motor

    Raises
    ------
    ValueError
        A K no viscous friction >= 0 can give with these c, R and tacho (K too high).
    """
    base = Ce110Motor(**parameters)
    c, r = base.torque_constant_nm_per_a, base.resistance_ohm
    total = base.tacho_gain_v_per_rad_s * base.drive_gain * c / (r * gain)  # b + c²/R
    b = total - c * c / r
    if b < 0.0:
        raise ValueError(f"K = {gain} needs negative viscous friction with c = {c}, R = {r}: lower c")
    # T_slow ≈ J/(b + c²/R) for L/R << T; one Newton-free correction for the armature's coupling:
    # the slow pole of the 2×2 system is solved for exactly by bisection on J.
    lo, hi = 1e-9, 1.0
    for _ in range(100):
        j = math.sqrt(lo * hi)
        t_slow = dataclasses.replace(base, inertia_kg_m2=j, viscous_friction_nm_s=b).poles_s()[0]
        lo, hi = (j, hi) if t_slow < time_constant_s else (lo, j)
    return dataclasses.replace(base, inertia_kg_m2=math.sqrt(lo * hi), viscous_friction_nm_s=b)


def _system_matrix(m: Ce110Motor) -> np.ndarray:
    """d[i, ω]/dt = A·[i, ω] + ... while moving."""
    r, ind, c = m.resistance_ohm, m.inductance_h, m.torque_constant_nm_per_a
    return np.array([[-r / ind, -c / ind], [c / m.inertia_kg_m2, -m.viscous_friction_nm_s / m.inertia_kg_m2]])


def _lags(motor: Ce110Motor) -> tuple[float, float, float]:
    """(T1, T2, rest): the largest lag, the second, and the sum of the others [s]."""
    slow, fast = motor.poles_s()
    lags = sorted([slow, fast, motor.tacho_filter_s], reverse=True)
    return lags[0], lags[1], sum(lags[2:])


def small_signal_fopdt(motor: Ce110Motor) -> FopdtModel:
    """The FOPDT of ``motor`` while moving: K the static slope, T the slow lag, the fast lags in L.

    T = T1, the slow electromechanical lag; L = delay + the armature lag + the tacho filter. For
    lags much shorter than T1 this is what an output-error fit of a step finds (it puts a short
    lag into the dead time, not half into T as Skogestad's half rule would). Friction, offset,
    ripple and the converters are left out: this is the plant a model-based design (the CasADi
    NLP) can take.

    Parameters
    ----------
    motor : Ce110Motor

    Returns
    -------
    FopdtModel
    """
    t1, t2, rest = _lags(motor)
    return FopdtModel(motor.moving_gain, t1, motor.drive_delay_s + t2 + rest)


def small_signal_p2d(motor: Ce110Motor) -> P2dModel:
    """The P2D of ``motor`` while moving: the two largest lags, the rest in the dead time.

    Parameters
    ----------
    motor : Ce110Motor

    Returns
    -------
    P2dModel
    """
    t1, t2, rest = _lags(motor)
    return P2dModel(motor.moving_gain, t1, t2, motor.drive_delay_s + rest)


def _paper_motor(**parameters) -> Ce110Motor:
    """A motor whose small-signal FOPDT is the paper's K, T, L (``tests/kernel/test_motor.py`` identifies it)."""
    # The armature lag and the tacho filter appear as dead time (small_signal_fopdt): the drive
    # delay is what remains of the paper's 32.5 ms.
    _, t2, rest = _lags(motor_for(0.946, 0.4425, **parameters))
    delay = 0.0325 - t2 - rest
    return motor_for(0.946, 0.4425, **{**parameters, "drive_delay_s": round(delay, 6)})


# The bench motor as a new user meets it: the paper's FOPDT while moving, with the friction
# (0.21 V Coulomb, 0.25 V static), +20 mV drive offset, a 5 ms tacho filter and 1 % ripple at 12
# pulses per revolution, 16-bit converters over ±10 V.
DEFAULT_MOTOR = _paper_motor(coulomb_friction_v=0.21, static_friction_v=0.25, drive_offset_v=0.02,
                             tacho_filter_s=0.005, ripple_fraction=0.01, ripple_pulses_per_rev=12)


def random_motor(seed: int) -> Ce110Motor:
    """A seeded random CE110 around the default: the issue's ranges of friction, offset, filter, ripple.

    Coulomb friction U(0, 0.4) V with static friction 1–1.3 times it, drive offset U(−50, 50) mV,
    tacho filter U(0, 30) ms, ripple U(0, 2) % at 8–16 pulses per revolution; K, T and the drive
    delay are the default's.

    Parameters
    ----------
    seed : int
        Seed of ``numpy.random.default_rng``.

    Returns
    -------
    Ce110Motor
    """
    rng = np.random.default_rng(seed)
    coulomb = float(rng.uniform(0.0, 0.4))
    return dataclasses.replace(
        DEFAULT_MOTOR, coulomb_friction_v=coulomb, static_friction_v=coulomb * float(rng.uniform(1.0, 1.3)),
        drive_offset_v=float(rng.uniform(-0.05, 0.05)), tacho_filter_s=float(rng.uniform(0.0, 0.03)),
        ripple_fraction=float(rng.uniform(0.0, 0.02)), ripple_pulses_per_rev=int(rng.integers(8, 17)))


def motor_with_ripple(model: FopdtModel, pulses_per_rev: int, ripple_fraction: float,
                      tacho_filter_s: float = 0.0) -> Ce110Motor:
    """A frictionless motor whose small-signal FOPDT is ``model``, with this tacho filter and ripple.

    What an identification knows of a servo whose tacho ripples (``servotune.sysid.ripple``): K,
    T, L, the pulses per revolution, the ripple's fraction before the filter and the filter. The
    filter and the armature lag are taken out of L into their own lags (L is at least their sum).

    Parameters
    ----------
    model : FopdtModel
        K, T [s], L [s] while moving.
    pulses_per_rev : int
    ripple_fraction : float
        a, in [0, 1).
    tacho_filter_s : float
        τ [s].

    Returns
    -------
    Ce110Motor
        Converters, drive and friction of the defaults but no friction and no offset.
    """
    base = motor_for(model.gain, model.time_constant_s, tacho_filter_s=float(tacho_filter_s),
                     ripple_fraction=float(ripple_fraction), ripple_pulses_per_rev=int(pulses_per_rev))
    _, t2, rest = _lags(base)
    return dataclasses.replace(base, drive_delay_s=max(0.0, model.dead_time_s - t2 - rest))


def apparent_frequency_hz(speed_rpm: float, pulses_per_rev: int, sample_time_s: float) -> float:
    """The frequency at which a ripple of ``pulses_per_rev`` at ``speed_rpm`` appears when sampled.

    Parameters
    ----------
    speed_rpm : float
    pulses_per_rev : int
    sample_time_s : float

    Returns
    -------
    float
        p·|n|/60 folded into [0, fs/2] [Hz].
    """
    fs = 1.0 / sample_time_s
    f = abs(pulses_per_rev * speed_rpm / 60.0)
    return abs(f - fs * round(f / fs))


def _quantise(value: float, bits: int, range_v: float) -> float:
    if bits <= 0:
        return value
    lsb = 2.0 * range_v / (1 << bits)
    return min(max(round(value / lsb) * lsb, -range_v), range_v - lsb)


class MotorState(NamedTuple):
    """Armature current [A], speed [rad/s], angle [rad], tacho filter outputs [V], direction, inputs.

    ``tacho_v`` is the filter's output with the ripple (what the ADC converts), ``tacho_clean_v``
    the same filter driven by g·ω alone (the noise- and ripple-free tacho). ``direction`` is +1
    or −1 while moving and 0 while stuck; ``u_hist`` holds the recent commands (load included,
    quantised), newest last, for the drive delay.
    """

    current_a: float
    speed_rad_s: float
    angle_rad: float
    tacho_v: float
    tacho_clean_v: float
    direction: int
    u_hist: tuple


class MotorPlant:
    """A :class:`Ce110Motor` sampled at ``sample_time_s``: the kernel's ``Plant`` protocol.

    Parameters
    ----------
    motor : Ce110Motor
        The physical parameters.
    sample_time_s : float
        Ts [s].
    substeps : int
        Sub-steps per sample for the armature, mechanics and tacho (default 20: 0.5 ms at 10 ms).
    """

    def __init__(self, motor: Ce110Motor, sample_time_s: float, substeps: int = 20) -> None:
        if not sample_time_s > 0.0:
            raise ValueError(f"sample_time_s must be > 0, got {sample_time_s}")
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.motor = motor
        self.sample_time_s = float(sample_time_s)
        self.substeps = int(substeps)
        h = self.sample_time_s / self.substeps
        self._h = h
        m = motor
        a = _system_matrix(m)
        # Augmented [A, B_v, B_τ; 0] gives Φ and the input integrals of a ZOH over h exactly.
        aug = np.zeros((4, 4))
        aug[:2, :2] = a
        aug[0, 2] = 1.0 / m.inductance_h  # armature voltage
        aug[1, 3] = -1.0 / m.inertia_kg_m2  # friction or load torque, against +ω
        e = expm(aug * h)
        self._phi = tuple(float(v) for v in e[:2, :2].ravel())
        self._gv = (float(e[0, 2]), float(e[1, 2]))
        self._gt = (float(e[0, 3]), float(e[1, 3]))
        self._stuck_decay = math.exp(-h * m.resistance_ohm / m.inductance_h)
        self._filter_decay = math.exp(-h / m.tacho_filter_s) if m.tacho_filter_s > 0.0 else 0.0
        ratio = m.drive_delay_s / self.sample_time_s
        self._delay_samples = int(math.floor(ratio + 1e-9))
        frac = max(0.0, ratio - self._delay_samples)
        self._old_substeps = int(round(frac * self.substeps))  # sub-steps still under u[k−d−1]
        c, r = m.torque_constant_nm_per_a, m.resistance_ohm
        self._coulomb_nm = c * m.coulomb_friction_v / r
        self._static_nm = c * m.static_friction_v / r

    @property
    def small_signal(self) -> FopdtModel:
        """The small-signal FOPDT (:func:`small_signal_fopdt`)."""
        return small_signal_fopdt(self.motor)

    def initial_state(self, u0_v: float = 0.0) -> MotorState:
        """Settled at the constant command ``u0_v``: moving at its steady speed outside the dead band.

        Parameters
        ----------
        u0_v : float
            Command held since long before [V] (load included).

        Returns
        -------
        MotorState
            Stuck (direction 0) when the drive voltage is within the Coulomb friction.
        """
        m = self.motor
        uq = _quantise(float(u0_v), m.dac_bits, m.dac_range_v)
        v = m._drive_voltage(uq)
        hist = (uq,) * (self._delay_samples + 2)
        if abs(v) <= m.coulomb_friction_v:
            return MotorState(v / m.resistance_ohm, 0.0, 0.0, 0.0, 0.0, 0, hist)
        w = m.steady_speed_v(uq) / m.tacho_gain_v_per_rad_s
        i = (v - m.torque_constant_nm_per_a * w) / m.resistance_ohm
        y = m.tacho_gain_v_per_rad_s * w
        return MotorState(i, w, 0.0, y, y, 1 if w > 0 else -1, hist)

    def step(self, state: MotorState, u_v: float, load_v: float = 0.0) -> MotorState:
        """Hold the command ``u_v`` (plus the input-referred ``load_v``) for one sample.

        Parameters
        ----------
        state : MotorState
            The state at instant k.
        u_v : float
            Command [V], quantised by the DAC.
        load_v : float
            Input-referred load [V], added at the drive's input (not quantised).

        Returns
        -------
        MotorState
            The state at instant k + 1.
        """
        m = self.motor
        uq = _quantise(float(u_v), m.dac_bits, m.dac_range_v) + float(load_v)
        hist = state.u_hist[1:] + (uq,)
        d = self._delay_samples
        v_old = m._drive_voltage(hist[-2 - d])
        v_new = m._drive_voltage(hist[-1 - d])
        p00, p01, p10, p11 = self._phi
        gv0, gv1 = self._gv
        gt0, gt1 = self._gt
        h = self._h
        tc, ts, c = self._coulomb_nm, self._static_nm, m.torque_constant_nm_per_a
        g, a_r, p = m.tacho_gain_v_per_rad_s, m.ripple_fraction, m.ripple_pulses_per_rev
        fdec = self._filter_decay
        i, w, th, s = state.current_a, state.speed_rad_s, state.angle_rad, state.direction
        yf, yc = state.tacho_v, state.tacho_clean_v
        for j in range(self.substeps):
            v = v_old if j < self._old_substeps else v_new
            if s == 0:
                # Stuck: the current rises with no back-EMF; the shaft breaks away once the
                # motor torque exceeds the static friction.
                i = v / m.resistance_ohm + (i - v / m.resistance_ohm) * self._stuck_decay
                if abs(c * i) > ts:
                    s = 1 if i > 0.0 else -1
                w_new = 0.0
            else:
                tau = tc if s > 0 else -tc
                i, w_new = (p00 * i + p01 * w + gv0 * v + gt0 * tau,
                            p10 * i + p11 * w + gv1 * v + gt1 * tau)
                if w_new * s <= 0.0:
                    # The speed reached zero within the sub-step: it stops there, and sticks
                    # unless the motor torque overcomes the static friction.
                    w_new = 0.0
                    torque = c * i
                    s = (1 if torque > 0.0 else -1) if abs(torque) > ts else 0
            th += 0.5 * (w + w_new) * h
            w = w_new
            clean = g * w
            raw = clean * (1.0 + a_r * math.sin(p * th)) if a_r else clean
            yf = raw + (yf - raw) * fdec
            yc = clean + (yc - clean) * fdec
        # Keep the angle bounded (only its phase matters for the ripple).
        th = math.fmod(th, 2.0 * math.pi)
        return MotorState(i, w, th, yf, yc, s, hist)

    def steady_input_v(self, y_v: float) -> float:
        """The constant command that holds the true speed at ``y_v`` [tacho V] on the moving branch.

        Parameters
        ----------
        y_v : float
            Speed in tacho volts; 0 gives the command that cancels the drive offset.

        Returns
        -------
        float
            The static curve inverted: the command [V].
        """
        m = self.motor
        c, r = m.torque_constant_nm_per_a, m.resistance_ohm
        w = float(y_v) / m.tacho_gain_v_per_rad_s
        v = w * (m.viscous_friction_nm_s + c * c / r) / (c / r)
        if w != 0.0:
            v += math.copysign(m.coulomb_friction_v, w)
        return v / m.drive_gain - m.drive_offset_v

    def output_v(self, state: MotorState) -> float:
        """The true output: the noise- and ripple-free tacho (g·ω through the tacho's filter) [V].

        What a run is judged on (the overshoot a designer means is the tacho's, without what
        the sensor adds); :meth:`speed_v` is the shaft's own speed.

        Parameters
        ----------
        state : MotorState

        Returns
        -------
        float
        """
        return state.tacho_clean_v

    def speed_v(self, state: MotorState) -> float:
        """The shaft speed in tacho volts, g·ω (no filter, ripple or noise).

        Parameters
        ----------
        state : MotorState

        Returns
        -------
        float
        """
        return self.motor.tacho_gain_v_per_rad_s * state.speed_rad_s

    def measure(self, state: MotorState, noise_v: float = 0.0) -> float:
        """What the card reads: the filtered tacho (ripple included) plus ``noise_v``, through the ADC.

        Parameters
        ----------
        state : MotorState
        noise_v : float
            Sensor noise of this sample [V].

        Returns
        -------
        float
        """
        m = self.motor
        return _quantise(state.tacho_v + noise_v, m.adc_bits, m.adc_range_v)
