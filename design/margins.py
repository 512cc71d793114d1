"""Small-signal robustness of a sampled loop: gain and phase margins, Ms and Mt (python-control).

Every controller here is linear where nothing saturates, so its feedback part is a discrete
transfer function C(z) from −y to u:

* PID (:class:`servotune.kernel.pid.PidController`), rectangular integral and backward-difference
  derivative with its optional first-order filter of time constant Tf:
  C(z) = Kp + Ki·Ts/(1 − z⁻¹) + Kd·(1 − z⁻¹)/(Tf + Ts − Tf·z⁻¹);
* PIDNN (:class:`servotune.kernel.pidnn.PidnnController`), every neuron inside its linear range:
  C(z) = −(u_scale/y_scale)·(w_P·W_yP + w_I·W_yI/(1 − z⁻¹) + w_D·W_yD·(1 − z⁻¹)).

The plant is the exact ZOH discretisation of :mod:`servotune.kernel.plant` (fractional delay
included): G(z) = (b_new·z⁻¹ + b_old·z⁻²)·z^(−d)/(1 − a·z⁻¹). The loop is L = C·G; the margins come
from :func:`control.stability_margins`, and Ms = max|1/(1 + L)|, Mt = max|L/(1 + L)| on a dense
grid up to the Nyquist frequency. Set-point weights and filters act outside the loop and do not
change these figures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from servotune.kernel.contract import Symbolic
from servotune.kernel.model import FopdtModel
from servotune.kernel.path_pid import PathPidController
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import discretise

GRID_POINTS = 4000
# Beyond this many whole samples of delay the closed-loop characteristic polynomial is too long to
# root reliably (and such a delay-dominant loop is outside what these margins summarise).
MAX_DELAY_SAMPLES = 300


@dataclass(frozen=True)
class LoopMargins:
    """Small-signal margins of one loop. Infinite margins (never crossed) are ``inf``."""

    gain_margin: float
    gain_margin_db: float
    phase_margin_deg: float
    crossover_rad_s: float
    ms: float
    mt: float
    stable: bool

    def to_dict(self) -> dict:
        return asdict(self)


def controller_polynomials(controller) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of C(z) in powers of z⁻¹, from −y to u, for a PID or a PIDNN (module docstring).

    Parameters
    ----------
    controller : PidController or PidnnController
        A dead-band compensation (``servotune.runtime.compensation``) is unwrapped through its
        ``inner`` controller: the compensation acts near zero command only.

    Returns
    -------
    (ndarray, ndarray)
        Numerator and denominator coefficients of z⁰, z⁻¹, ….
    """
    c = getattr(controller, "inner", controller)
    ts = c.sample_time_s
    if isinstance(c, (PidController, PathPidController)):
        # (the path PID's feedback is a PID on −y with no derivative filter; its path is outside the loop)
        kp, ki, kd = c.kp, c.ki_per_s, c.kd_s
        tf = c._filter_time_s() if isinstance(c, PidController) else 0.0
        # Kp + Ki·Ts/(1 − q) + Kd·(1 − q)/(Tf + Ts − Tf·q), q = z⁻¹, over the common denominator.
        den_i = np.array([1.0, -1.0])
        den_d = np.array([tf + ts, -tf])
        den = np.convolve(den_i, den_d)
        num = kp * den + ki * ts * np.append(den_d, 0.0) + kd * np.convolve([1.0, -1.0], den_i)
        return num, den
    if isinstance(c, PidnnController):
        (w_rp, w_yp), (w_ri, w_yi), (w_rd, w_yd) = c.input_weights
        w_p, w_i, w_d = c.output_weights
        g = -c.u_scale_v / c.y_scale_v
        p, i, d = g * w_p * w_yp, g * w_i * w_yi, g * w_d * w_yd
        # p + i/(1 − q) + d·(1 − q) over (1 − q).
        return np.array([p + i + d, -p - 2.0 * d, d]), np.array([1.0, -1.0])
    raise TypeError(f"no small-signal form for a {type(c).__name__}")


def plant_polynomials(model: FopdtModel, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of the sampled FOPDT G(z) in powers of z⁻¹ (module docstring)."""
    p = discretise(model, sample_time_s)
    num = np.zeros(p.delay_samples + 3)
    num[p.delay_samples + 1] = p.b_new
    num[p.delay_samples + 2] = p.b_old
    return num, np.array([1.0, -p.a])


def _to_z(coeffs: np.ndarray, length: int) -> np.ndarray:
    # Coefficients of z⁻ⁿ, n = 0.., as a polynomial in z of degree length − 1 (multiply by z^(length−1)).
    out = np.zeros(length)
    out[: coeffs.size] = coeffs
    return out


def _crossing(x0: float, x1: float, f0: float, f1: float) -> float:
    # Linear interpolation of where f crosses 0 between (x0, f0) and (x1, f1).
    return x0 + (x1 - x0) * f0 / (f0 - f1)


def loop_margins(controller, model: FopdtModel) -> LoopMargins:
    """Gain margin, phase margin, Ms and Mt of ``controller`` on ``model`` (module docstring).

    The loop is a python-control discrete transfer function; its frequency response on a dense
    log-spaced grid up to Nyquist gives the crossings (interpolated between grid points) and the
    peaks, its closed-loop poles the stability. The gain margin is the smallest 1/|L| where the
    phase crosses −180°, the phase margin the smallest 180° + ∠L where |L| crosses 1 (inf where
    there is no such crossing).

    Parameters
    ----------
    controller : PidController or PidnnController
    model : FopdtModel

    Returns
    -------
    LoopMargins

    Raises
    ------
    TypeError
        For a controller with no small-signal form here.
    ValueError
        For a dead time beyond :data:`MAX_DELAY_SAMPLES` samples.
    """
    import control  # python-control, the design side's frequency analysis

    ts = controller.sample_time_s
    cn, cd = controller_polynomials(controller)
    gn, gd = plant_polynomials(model, ts)
    if gn.size - 3 > MAX_DELAY_SAMPLES:
        raise ValueError(f"a dead time of {gn.size - 3} samples is beyond the margins' "
                         f"{MAX_DELAY_SAMPLES}-sample limit")
    ln, ld = np.convolve(cn, gn), np.convolve(cd, gd)
    n = max(ln.size, ld.size)
    loop = control.tf(_to_z(ln, n), _to_z(ld, n), ts)
    stable = bool(np.all(np.abs(control.poles(control.feedback(loop, 1))) < 1.0 - 1e-12))
    omega = np.geomspace(1e-3, math.pi / ts * (1 - 1e-9), GRID_POINTS)
    resp = control.frequency_response(loop, omega)
    l_jw = np.asarray(resp.complex).ravel()
    mag, im, re = np.abs(l_jw), l_jw.imag, l_jw.real
    lw = np.log(omega)
    gm = math.inf
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        x = _crossing(lw[k], lw[k + 1], im[k], im[k + 1])
        re_x = np.interp(x, lw[k:k + 2], re[k:k + 2])
        if re_x < 0.0:
            gm = min(gm, float(1.0 / abs(re_x)))
    pm, wc = math.inf, math.nan
    lm = np.log(np.maximum(mag, 1e-300))
    for k in np.flatnonzero(np.sign(lm[:-1]) != np.sign(lm[1:])):
        x = _crossing(lw[k], lw[k + 1], lm[k], lm[k + 1])
        phase = np.interp(x, lw[k:k + 2], np.unwrap(np.angle(l_jw[k:k + 2])))
        margin = (math.degrees(phase) + 180.0) % 360.0
        margin = margin - 360.0 if margin > 180.0 else margin
        if margin < pm:
            pm, wc = float(margin), math.exp(x)
    s = np.abs(1.0 / (1.0 + l_jw))
    t = np.abs(l_jw / (1.0 + l_jw))
    return LoopMargins(gm, 20.0 * math.log10(gm) if math.isfinite(gm) else math.inf, pm, wc,
                       float(np.max(s)) if stable else math.inf, float(np.max(t)) if stable else math.inf, stable)


def margins_over(controller, models: Sequence[FopdtModel]) -> dict:
    """:func:`loop_margins` on each model, and the worst of each figure over them.

    Parameters
    ----------
    controller : PidController or PidnnController
    models : sequence of FopdtModel

    Returns
    -------
    dict
        ``nominal`` (the first model's margins), ``worst`` (smallest GM and PM, largest Ms and Mt).
    """
    each = [loop_margins(controller, m) for m in models]
    worst = {"gain_margin": min(m.gain_margin for m in each), "phase_margin_deg": min(m.phase_margin_deg for m in each),
             "ms": max(m.ms for m in each), "mt": max(m.mt for m in each), "stable": all(m.stable for m in each)}
    return {"nominal": each[0].to_dict(), "worst": worst}


# ---------------------------------------------------------------------------------------------
# The sensitivity peak as the design sees it: vectorised over candidates, and the same formula
# on CasADi symbols in servotune.design._casadi (one definition, two kinds of number).

MS_GRID_POINTS = 120  # the design's grid: log-spaced from 0.05/T_Σ-ish to Nyquist
MS_JUDGE_POINTS = 600  # the exact judgement's grid


def frequency_grid(sample_time_s: float, n: int = MS_GRID_POINTS, lowest_rad_s: float = 0.1) -> np.ndarray:
    """Log-spaced frequencies [rad/s] from ``lowest_rad_s`` to just below the Nyquist frequency."""
    return np.geomspace(lowest_rad_s, math.pi / sample_time_s * (1.0 - 1e-6), n)


def plant_response(model: FopdtModel, sample_time_s: float, omega_rad_s: np.ndarray) -> np.ndarray:
    """G(e^{jωTs}) of the sampled FOPDT at ``omega_rad_s`` (complex)."""
    num, den = plant_polynomials(model, sample_time_s)
    q = np.exp(-1j * omega_rad_s * sample_time_s)
    return np.polyval(num[::-1], q) / np.polyval(den[::-1], q)


def pidnn_pid_terms(weights: Symbolic, u_scale_v: float, y_scale_v: float) -> tuple:
    """(p, i, d) of the PIDNN's small-signal feedback C = p + i/(1 − z⁻¹) + d·(1 − z⁻¹) from its
    nine weights (columns over candidates, or symbols): g·w_P·W_yP, g·w_I·W_yI, g·w_D·W_yD with
    g = −u_scale/y_scale (the module docstring)."""
    g = -u_scale_v / y_scale_v
    return g * weights[6] * weights[1], g * weights[7] * weights[3], g * weights[8] * weights[5]


def return_difference(p: Symbolic, i: Symbolic, d: Symbolic, g_re: Symbolic, g_im: Symbolic, cos_w: Symbolic,
                      sin_w: Symbolic) -> tuple:
    """Re and Im of 1 + C·G at one frequency, C = p + i/(1 − q) + d·(1 − q), q = e^{−jωTs}.

    Written with real arithmetic only, so that numpy arrays and CasADi symbols both take it.
    1/(1 − q) = 1/2 − j·sin/(2·(1 − cos)), 1 − q = (1 − cos) + j·sin.
    """
    c_re = p + 0.5 * i + d * (1.0 - cos_w)
    c_im = -i * sin_w / (2.0 * (1.0 - cos_w)) + d * sin_w
    return 1.0 + c_re * g_re - c_im * g_im, c_re * g_im + c_im * g_re


def pidnn_ms(weights: np.ndarray, models: Sequence[FopdtModel], sample_time_s: float, u_scale_v: float = 10.0,
             y_scale_v: float = 10.0, n: int = MS_JUDGE_POINTS) -> np.ndarray:
    """The largest sensitivity peak over ``models`` of each candidate's small-signal loop.

    Parameters
    ----------
    weights : ndarray, shape (n_candidates, 9)
    models : sequence of FopdtModel
    sample_time_s : float
    u_scale_v, y_scale_v : float
        The network's scales [V].
    n : int
        Grid points.

    Returns
    -------
    ndarray, shape (n_candidates,)
        max over models and the grid of 1/|1 + L|; inf where 1 + L reaches 0.
    """
    w = np.asarray(weights, dtype=float)
    p, i, d = pidnn_pid_terms(w.T, u_scale_v, y_scale_v)
    return terms_ms(p, i, d, models, sample_time_s, n)


def pid_ms(gains: np.ndarray, models: Sequence[FopdtModel], sample_time_s: float,
           n: int = MS_JUDGE_POINTS) -> np.ndarray:
    """:func:`pidnn_ms` for PID candidates: rows (Kp, Ki [1/s], Kd [s], ...) of the kernel's PID law.

    Its feedback is C = Kp + Ki·Ts/(1 − z⁻¹) + (Kd/Ts)·(1 − z⁻¹) (the integral includes this
    sample's error); set-point weights and filters do not enter the loop.

    Parameters
    ----------
    gains : ndarray, shape (n_candidates, >= 3)
    models : sequence of FopdtModel
    sample_time_s : float
    n : int
        Grid points.

    Returns
    -------
    ndarray, shape (n_candidates,)
    """
    g = np.asarray(gains, dtype=float)
    return terms_ms(g[:, 0], g[:, 1] * sample_time_s, g[:, 2] / sample_time_s, models, sample_time_s, n)


def terms_ms(p: np.ndarray, i: np.ndarray, d: np.ndarray, models: Sequence[FopdtModel], sample_time_s: float,
             n: int = MS_JUDGE_POINTS) -> np.ndarray:
    """The largest sensitivity peak over ``models`` of C = p + i/(1 − z⁻¹) + d·(1 − z⁻¹) per candidate.

    Parameters
    ----------
    p, i, d : ndarray, shape (n_candidates,)
    models : sequence of FopdtModel
    sample_time_s : float
    n : int
        Grid points.

    Returns
    -------
    ndarray, shape (n_candidates,)
    """
    p, i, d = (np.asarray(x, dtype=float)[:, None] for x in (p, i, d))
    omega = frequency_grid(sample_time_s, n)
    cos_w, sin_w = np.cos(omega * sample_time_s), np.sin(omega * sample_time_s)
    out = np.zeros(p.shape[0])
    for m in models:
        g = plant_response(m, sample_time_s, omega)
        re, im = return_difference(p, i, d, g.real, g.imag, cos_w, sin_w)
        with np.errstate(divide="ignore"):
            out = np.maximum(out, np.max(1.0 / np.sqrt(re * re + im * im), axis=1))
    return out
