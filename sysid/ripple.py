"""Commutator ripple seen for what it is: a periodic component, estimated, not counted as noise.

A DC tacho's output carries a ripple periodic in the shaft angle (``p`` periods per revolution).
At a constant speed n [RPM] it is a sinusoid at p·n/60 Hz, which the sampling at fs folds to an
apparent frequency in [0, fs/2]. Read as white noise it inflates σ (2.3–2.5 RPM for 0.5 RPM of
true noise on the issue's motor), and every allowance built on σ widens with it.

On a window where the speed is settled (a held level, or the settled part of a closed-loop
segment) :func:`estimate_ripple` finds the periodogram's peak, refines its frequency by least
squares, and keeps the sinusoid only when Fisher's test says it is there (the peak's share of the
periodogram, against white noise, at ``SIGNIFICANCE``). What remains is the white-noise σ.
:func:`record_ripple` does it on every held level of a record and, from the apparent frequencies
at the levels' speeds, names the number of pulses per revolution that explains them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from servotune.kernel.model import RPM_PER_VOLT
from servotune.kernel.motor import apparent_frequency_hz
from servotune.sysid.static_curve import settled_windows

SIGNIFICANCE = 1e-3  # Fisher's g test, the chance that white noise alone gives such a peak
MIN_SAMPLES = 64
PULSES_RANGE = (2, 40)


@dataclass(frozen=True)
class RippleEstimate:
    """A sinusoid found in a settled window, and the noise left without it.

    Attributes
    ----------
    frequency_hz : float
        Apparent frequency in the sampled record [Hz] (folded into [0, fs/2]).
    amplitude_v : float
        Its amplitude [V] (0 when not significant).
    significant : bool
        Fisher's test rejects white noise at ``SIGNIFICANCE``.
    noise_std_v : float
        Standard deviation of the window without the trend and the sinusoid [V].
    raw_std_v : float
        Standard deviation of the window without the trend [V] (what a white-noise reading gives).
    p_value : float
        Fisher's test.
    """

    frequency_hz: float
    amplitude_v: float
    significant: bool
    noise_std_v: float
    raw_std_v: float
    p_value: float

    def to_dict(self) -> dict:
        return {"frequency_hz": self.frequency_hz, "amplitude_v": self.amplitude_v,
                "significant": self.significant, "noise_std_v": self.noise_std_v, "raw_std_v": self.raw_std_v,
                "p_value": self.p_value}


def _sinusoid_fit(y: np.ndarray, k: np.ndarray, f: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    x = np.column_stack([np.cos(2 * np.pi * f * ts * k), np.sin(2 * np.pi * f * ts * k)])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return coef, y - x @ coef


def _fisher_p(g: float, m: int) -> float:
    """P(max periodogram share >= g) for white noise over m Fourier frequencies (first term, capped)."""
    if g <= 0.0:
        return 1.0
    return float(min(1.0, m * (1.0 - g) ** (m - 1)))


def estimate_ripple(y_v, sample_time_s: float) -> RippleEstimate:
    """The strongest sinusoid of a settled window of output, if significant, and the noise without it.

    Parameters
    ----------
    y_v : array_like, shape (n,)
        A window of output at a constant speed [V]; a linear trend is removed first.
    sample_time_s : float
        Ts [s].

    Returns
    -------
    RippleEstimate

    Raises
    ------
    ValueError
        Fewer than ``MIN_SAMPLES`` samples.
    """
    y = np.asarray(y_v, dtype=float)
    n = y.size
    if n < MIN_SAMPLES:
        raise ValueError(f"{n} samples; a ripple estimate needs {MIN_SAMPLES} or more")
    ts = float(sample_time_s)
    k = np.arange(n, dtype=float)
    trend = np.polyval(np.polyfit(k, y, 1), k)
    e = y - trend
    raw_std = float(np.std(e, ddof=2))
    spectrum = np.abs(np.fft.rfft(e)) ** 2
    inner = spectrum[1:(n - 1) // 2 + 1]  # Fourier frequencies strictly between 0 and fs/2
    if inner.size < 4 or not np.any(inner > 0.0):
        return RippleEstimate(0.0, 0.0, False, raw_std, raw_std, 1.0)
    j = int(np.argmax(inner)) + 1
    p_value = _fisher_p(float(inner[j - 1] / inner.sum()), inner.size)
    # Refine the frequency between the neighbouring Fourier bins by least squares.
    df = 1.0 / (n * ts)
    grid = np.linspace((j - 1) * df, (j + 1) * df, 41)
    ssr = [float(r @ r) for r in (_sinusoid_fit(e, k, f, ts)[1] for f in grid)]
    f_best = float(grid[int(np.argmin(ssr))])
    coef, resid = _sinusoid_fit(e, k, f_best, ts)
    significant = p_value < SIGNIFICANCE
    if not significant:
        return RippleEstimate(f_best, 0.0, False, raw_std, raw_std, p_value)
    return RippleEstimate(f_best, float(math.hypot(*coef)), True, float(np.std(resid, ddof=4)), raw_std, p_value)


def remove_ripple(y_v, sample_time_s: float) -> tuple[np.ndarray, RippleEstimate]:
    """``y_v`` without its significant sinusoid (unchanged when there is none).

    Parameters
    ----------
    y_v : array_like, shape (n,)
        A window at a constant speed [V].
    sample_time_s : float
        Ts [s].

    Returns
    -------
    cleaned : ndarray, shape (n,)
    estimate : RippleEstimate
    """
    y = np.asarray(y_v, dtype=float)
    est = estimate_ripple(y, sample_time_s)
    if not est.significant:
        return y.copy(), est
    k = np.arange(y.size, dtype=float)
    trend = np.polyval(np.polyfit(k, y, 1), k)
    _, resid = _sinusoid_fit(y - trend, k, est.frequency_hz, float(sample_time_s))
    return trend + resid, est


@dataclass(frozen=True)
class RippleReport:
    """Ripple and noise over the held levels of a record.

    Attributes
    ----------
    noise_std_v : float
        Pooled white-noise σ over the levels, ripple removed [V].
    raw_std_v : float
        The same without removing the ripple [V] (what a white-noise reading would report).
    ripple_fraction : float or None
        Median amplitude / |speed| over the levels with significant ripple (as the tacho's
        filter passes it).
    pulses_per_rev : int or None
        The pulses per revolution whose apparent frequencies match every such level (None when
        fewer than two levels show ripple or none matches).
    levels : tuple of dict
        Per level: ``u_v``, ``y_v`` and the :class:`RippleEstimate`'s keys.
    """

    noise_std_v: float
    raw_std_v: float
    ripple_fraction: float | None
    pulses_per_rev: int | None
    levels: tuple

    @property
    def noise_std_rpm(self) -> float:
        return self.noise_std_v * RPM_PER_VOLT

    def to_dict(self) -> dict:
        return {"noise_std_v": self.noise_std_v, "noise_std_rpm": self.noise_std_rpm, "raw_std_v": self.raw_std_v,
                "ripple_fraction": self.ripple_fraction, "pulses_per_rev": self.pulses_per_rev,
                "levels": list(self.levels)}


def record_ripple(t_s, u_v, y_v) -> RippleReport:
    """Estimate ripple and white noise on every settled held level of a record.

    Parameters
    ----------
    t_s, u_v, y_v : array_like, shape (n,)
        A record of held levels (a staircase, or a step's two levels) [s, V, V].

    Returns
    -------
    RippleReport

    Raises
    ------
    ValueError
        No held level long enough (``MIN_SAMPLES`` settled samples).
    """

    t = np.asarray(t_s, dtype=float)
    ts = float(np.median(np.diff(t)))
    rows, noise_ss, raw_ss, dof = [], 0.0, 0.0, 0
    for u_level, window in settled_windows(t, u_v, y_v, MIN_SAMPLES):
        est = estimate_ripple(window, ts)
        rows.append({"u_v": u_level, "y_v": float(np.mean(window)), "n_samples": int(window.size), **est.to_dict()})
        noise_ss += est.noise_std_v ** 2 * window.size
        raw_ss += est.raw_std_v ** 2 * window.size
        dof += window.size
    if not rows:
        raise ValueError(f"no held level with {MIN_SAMPLES} settled samples: nothing to read the ripple on")
    rippled = [r for r in rows if r["significant"] and abs(r["y_v"]) > 0.0]
    fraction = float(np.median([r["amplitude_v"] / abs(r["y_v"]) for r in rippled])) if rippled else None
    pulses = None
    if len(rippled) >= 2:
        # Each level's frequency is known to about a third of its window's bin; the speed's own
        # error moves the prediction by p·Δn/60. The best p within that of every level is named.
        best = math.inf
        for p in range(PULSES_RANGE[0], PULSES_RANGE[1] + 1):
            miss = [abs(apparent_frequency_hz(r["y_v"] * RPM_PER_VOLT, p, ts) - r["frequency_hz"])
                    * r["n_samples"] * ts for r in rippled]  # in bins of each window
            if max(miss) <= 0.5 and sum(miss) < best:
                pulses, best = p, sum(miss)
    return RippleReport(math.sqrt(noise_ss / dof), math.sqrt(raw_ss / dof), fraction, pulses, tuple(rows))


def ripple_filter_s(report: RippleReport, pulses_per_rev: int, filter_max_s: float = 0.1) -> tuple[float, float]:
    """The tacho filter τ that explains how the ripple's fraction falls with speed across the levels.

    A first-order filter passes the ripple at p·ω with gain 1/√(1 + (p·ω·τ)²), so the fraction
    a_i = A_i/|y_i| of the levels is a·|H(p·ω_i)|: the τ (on a grid of 0.1 ms) and a of least
    squares. Two levels of different speed suffice (the autotune's step experiment has them).

    Parameters
    ----------
    report : RippleReport
        :func:`record_ripple` of the record.
    pulses_per_rev : int
        p.
    filter_max_s : float
        Largest τ considered [s].

    Returns
    -------
    (float, float)
        τ [s] and the ripple fraction a before the filter; (0, the median fraction) with fewer
        than two levels of significant ripple at different speeds, (0, 0) with none.
    """
    rows = [r for r in report.levels if r["significant"] and abs(r["y_v"]) > 0.0]
    speeds = np.array([abs(r["y_v"]) * RPM_PER_VOLT * 2.0 * math.pi / 60.0 for r in rows])  # rad/s
    fractions = np.array([r["amplitude_v"] / abs(r["y_v"]) for r in rows])
    if len(rows) < 2 or np.ptp(speeds) < 0.2 * float(speeds.max()):
        return 0.0, float(np.median(fractions)) if rows else 0.0
    best, best_a, best_ssr = 0.0, 0.0, math.inf
    for tau in np.arange(0.0, filter_max_s + 1e-12, 1e-4):
        h = 1.0 / np.sqrt(1.0 + (pulses_per_rev * speeds * tau) ** 2)
        a = float(h @ fractions / (h @ h))
        ssr = float(np.sum((fractions - a * h) ** 2))
        if ssr < best_ssr:
            best, best_a, best_ssr = float(tau), a, ssr
    return best, best_a


def residual_ripple(t_s, u_v, residual_v) -> dict | None:
    """:func:`record_ripple` of a fit's residual, as a report entry (None without a long held level).

    Parameters
    ----------
    t_s, u_v : array_like
        The record's time [s] and command [V].
    residual_v : array_like
        Output minus the model's [V].

    Returns
    -------
    dict or None
        ``noise_std_v`` (ripple removed), ``raw_std_v``, ``ripple_fraction`` (of the residual's
        level: None here), ``pulses_per_rev``, ``levels``.
    """
    try:
        report = record_ripple(t_s, u_v, residual_v)
    except ValueError:
        return None
    out = report.to_dict()
    out["ripple_amplitude_v"] = max((r["amplitude_v"] for r in report.levels), default=0.0)
    del out["ripple_fraction"], out["pulses_per_rev"]  # a residual has no speed to relate them to
    return out


def without_ripple(r_v, residual_v, sample_time_s: float) -> np.ndarray:
    """A closed-loop residual with the ripple of each set-point segment's settled half removed.

    Within a segment of constant set-point the speed settles, and the ripple is a sinusoid at one
    apparent frequency: :func:`remove_ripple` takes it out of the segment's second half where it
    is significant. Elsewhere (transients, segments without ripple) the residual is unchanged, so
    a plant without ripple gets its residual back as it was. A sinusoid is taken out only when
    that narrows the bulk of the window (its median absolute deviation, by 5 %): a short
    excursion the model misses makes a periodogram peak too, but is no ripple.

    Parameters
    ----------
    r_v : array_like, shape (n,)
        Set-point [V] (its changes delimit the segments).
    residual_v : array_like, shape (n,)
        Logged output minus the model's [V].
    sample_time_s : float
        Ts [s].

    Returns
    -------
    ndarray, shape (n,)
    """
    r = np.asarray(r_v, dtype=float)
    out = np.array(residual_v, dtype=float)
    edges = np.flatnonzero(np.abs(np.diff(r)) > 1e-12) + 1
    for a, b in zip(np.concatenate([[0], edges]), np.concatenate([edges, [r.size]])):
        start = int(a + (b - a) // 2)
        if b - start >= MIN_SAMPLES:
            window = out[start:b]
            cleaned, est = remove_ripple(window, sample_time_s)
            # A ripple narrows the bulk of the residual once removed; a short excursion (which
            # also makes a periodogram peak) does not, and is left for the metrics to see.
            if est.significant and _mad(cleaned - np.median(cleaned)) < 0.95 * _mad(window - np.median(window)):
                out[start:b] = cleaned
    return out


def _mad(x: np.ndarray) -> float:
    return float(np.median(np.abs(x)))


def structure_factor(r_v, residual_v, sample_time_s: float) -> float:
    """How much more a residual holds than white noise: its σ over the white-noise σ (>= 1).

    The white-noise σ is read from third differences (which all but cancel anything slow: a
    structure the model misses shows at the frequencies of the response, not at Nyquist), the
    residual's σ after :func:`without_ripple`. A well-specified fit gives about 1; a model that
    misses part of the plant more. Intervals computed as if the residual were white noise are
    too narrow by about this factor.

    Parameters
    ----------
    r_v : array_like, shape (n,)
        Set-point [V] (the segments for the ripple removal).
    residual_v : array_like, shape (n,)
        Logged output minus the model's [V].
    sample_time_s : float
        Ts [s].

    Returns
    -------
    float
    """
    cleaned = without_ripple(r_v, residual_v, sample_time_s)
    if cleaned.size < 8:
        return 1.0
    white = float(np.median(np.abs(np.diff(cleaned, 3))) / (0.6745 * math.sqrt(20.0)))
    spread = float(np.std(cleaned))  # not a robust spread: a misfit is few samples, and it counts
    return max(1.0, spread / white) if white > 0.0 else 1.0
