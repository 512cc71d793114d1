"""Exact zero-order-hold discretisation of an FOPDT plant with a fractional dead time.

Numpy only: the design simulator and the runtime's simulated backend both step this plant, so
what is designed is what is run.

With L = (d + f)·Ts, d whole samples and 0 <= f < 1, the input held over [kTs, (k+1)Ts) reaches
the lag as u[k−d−1] for the first f·Ts of the interval and u[k−d] for the rest (the modified
z-transform). Integrating the lag exactly over both parts gives

    y[k+1] = a·y[k] + b_new·u[k−d] + b_old·u[k−d−1],
    a = e^(−Ts/T),  b_new = K·(1 − e^(−(1−f)·Ts/T)),  b_old = K·(e^(−(1−f)·Ts/T) − a),

which is exact at the sample instants for any L, not a rounding of L to whole samples.

The :class:`Plant` protocol (explicit state, one step per sample, a rest state at an operating
point) is what the closed loops step: :class:`FopdtPlant` wraps this recursion, :class:`P2dPlant`
samples two lags exactly, and ``servotune.kernel.motor.MotorPlant`` is the physical CE110.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from servotune.kernel.contract import State, Symbolic
from servotune.kernel.model import FopdtModel, P2dModel


@dataclass(frozen=True)
class DiscreteFopdt:
    """The sampled plant: y[k+1] = a·y[k] + b_new·u[k−d] + b_old·u[k−d−1] (deviation variables)."""

    a: float
    b_new: float
    b_old: float
    delay_samples: int
    sample_time_s: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.a < 1.0):
            raise ValueError(f"pole a must be in [0, 1), got {self.a}")
        if self.delay_samples < 0:
            raise ValueError("delay_samples must be >= 0")
        if not self.sample_time_s > 0.0:
            raise ValueError("sample_time_s must be > 0")

    @property
    def buffer_length(self) -> int:
        """How many past inputs the plant must remember: u[k−d−1] … u[k] (:func:`history_length`)."""
        return history_length(self.delay_samples)


def history_length(delay_samples: int) -> int:
    """How many recent inputs a plant with ``delay_samples`` whole samples of delay reads: d + 2.

    Parameters
    ----------
    delay_samples : int
        d, the whole samples of the dead time.

    Returns
    -------
    int
        d + 2 (u[k−d−1] … u[k]).
    """
    return delay_samples + 2


def discretise(model: FopdtModel, sample_time_s: float) -> DiscreteFopdt:
    """Exact ZOH discretisation of ``model`` at ``sample_time_s``, fractional delay included."""
    if not sample_time_s > 0.0:
        raise ValueError(f"sample_time_s must be > 0, got {sample_time_s}")
    ratio = model.dead_time_s / sample_time_s
    d = int(math.floor(ratio + 1e-12))
    f = max(0.0, ratio - d)
    if f < 1e-12:
        f = 0.0
    a = math.exp(-sample_time_s / model.time_constant_s)
    mid = math.exp(-(1.0 - f) * sample_time_s / model.time_constant_s)
    return DiscreteFopdt(
        a=a,
        b_new=model.gain * (1.0 - mid),
        b_old=model.gain * (mid - a),
        delay_samples=d,
        sample_time_s=sample_time_s,
    )


class PlantState(NamedTuple):
    """Lag output ``y`` [V] and the recent inputs ``u_hist`` [V], newest last (length d + 2)."""

    y: float
    u_hist: tuple


def initial_state(plant: DiscreteFopdt, u0_v: float = 0.0, gain: float | None = None) -> PlantState:
    """Steady state at the constant input ``u0_v``: y = K·u0 (``gain`` = K, needed when u0 != 0)."""
    y0 = 0.0 if u0_v == 0.0 else (gain if gain is not None else _dc_gain(plant)) * u0_v
    return PlantState(y=float(y0), u_hist=(float(u0_v),) * plant.buffer_length)


def _dc_gain(plant: DiscreteFopdt) -> float:
    return (plant.b_new + plant.b_old) / (1.0 - plant.a)


def fopdt_next(a: Symbolic, b_new: Symbolic, b_old: Symbolic, y: Symbolic, u_new: Symbolic,
               u_old: Symbolic) -> Symbolic:
    """The FOPDT recursion, the one definition every loop of the project steps.

    y[k+1] = a·y[k] + b_old·u[k−d−1] + b_new·u[k−d] (the module docstring). Written with
    operators only, so it runs on floats, on numpy arrays (many plants or candidates at once)
    and on CasADi symbols alike.

    Parameters
    ----------
    a, b_new, b_old : float, ndarray or symbol
        The sampled plant's pole and input weights (:class:`DiscreteFopdt`).
    y : float, ndarray or symbol
        Output at instant k [V].
    u_new, u_old : float, ndarray or symbol
        The inputs u[k−d] and u[k−d−1] [V] (the plant's input, load included).

    Returns
    -------
    same kind as ``y``
        Output at instant k + 1 [V].
    """
    return a * y + (b_old * u_old + b_new * u_new)


def delayed_inputs(hist: Sequence[Symbolic] | np.ndarray, delay_samples: int) -> tuple:
    """(u[k−d], u[k−d−1]) from the recent inputs ``hist``, newest (u[k]) last.

    Parameters
    ----------
    hist : sequence
        At least d + 2 inputs (floats, arrays or symbols), oldest first.
    delay_samples : int
        d, the whole samples of the dead time.

    Returns
    -------
    tuple
        ``(u_new, u_old)`` for :func:`fopdt_next`.
    """
    return hist[-1 - delay_samples], hist[-2 - delay_samples]


def step(plant: DiscreteFopdt, state: PlantState, u_v: float) -> PlantState:
    """Hold ``u_v`` for one sample; return the state at the next sample instant.

    ``state.y`` is the output at the current instant (what a sensor reads before ``u_v`` is
    computed); the returned state's ``y`` is the output one sample later.

    Parameters
    ----------
    plant : DiscreteFopdt
        The sampled plant.
    state : PlantState
        Output and recent inputs at instant k.
    u_v : float
        Input held over [kTs, (k+1)Ts) [V].

    Returns
    -------
    PlantState
        The state at instant k + 1.
    """
    hist = state.u_hist[1:] + (float(u_v),)
    u_new, u_old = delayed_inputs(hist, plant.delay_samples)
    return PlantState(y=fopdt_next(plant.a, plant.b_new, plant.b_old, state.y, u_new, u_old), u_hist=hist)


def simulate(plant: DiscreteFopdt, u_v: np.ndarray, u0_v: float = 0.0, gain: float | None = None) -> np.ndarray:
    """Open-loop response at the sample instants to the held input sequence ``u_v`` (:func:`fopdt_next`).

    Parameters
    ----------
    plant : DiscreteFopdt
        The sampled plant.
    u_v : array_like, shape (n,)
        Input held over each sample [V].
    u0_v : float
        The plant starts in steady state at this input (also the input before the start).
    gain : float, optional
        K, needed for the steady output K·u0 when ``u0_v`` != 0 (else taken from the plant).

    Returns
    -------
    ndarray, shape (n,)
        ``y[k]``, the output at instant k (before ``u_v[k]`` acts) [V].
    """
    u = np.asarray(u_v, dtype=float)
    d = plant.delay_samples
    # ext[k + j] is u[k − d − 1 + j]: the inputs before the start are the steady input.
    ext = np.concatenate([np.full(d + 1, float(u0_v)), u]).tolist()
    y = np.empty(u.size)
    y_k = initial_state(plant, u0_v, gain).y
    a, b_new, b_old = plant.a, plant.b_new, plant.b_old
    for k in range(u.size):  # a first-order recursion; short records only (tests, experiments)
        y[k] = y_k
        y_k = fopdt_next(a, b_new, b_old, y_k, ext[k + 1], ext[k])
    return y


# --- The Plant protocol -------------------------------------------------------------------------

@runtime_checkable
class Plant(Protocol[State]):
    """What a closed loop needs of a sampled plant: explicit state, one step per sample.

    ``initial_state(u0_v)`` is the plant settled at a constant input (its operating point);
    ``step(state, u_v, load_v)`` holds the command and the input-referred load for one sample;
    ``output_v(state)`` is the true output at the instant (what metrics judge); ``measure(state,
    noise_v)`` is what the sensor reads (for a physical motor: filter, ripple and ADC included);
    ``steady_input_v(y_v)`` the constant command that holds the output at ``y_v``. Implemented by
    :class:`FopdtPlant`, :class:`P2dPlant` and ``servotune.kernel.motor.MotorPlant``; ``State`` is
    the plant's own state type (:class:`PlantState`, :class:`P2dState`, ...).
    """

    sample_time_s: float

    def initial_state(self, u0_v: float = 0.0) -> State: ...

    def step(self, state: State, u_v: float, load_v: float = 0.0) -> State: ...

    def output_v(self, state: State) -> float: ...

    def measure(self, state: State, noise_v: float = 0.0) -> float: ...

    def steady_input_v(self, y_v: float) -> float: ...


class FopdtPlant:
    """An FOPDT model sampled exactly (:func:`discretise`) on the :class:`Plant` protocol.

    Parameters
    ----------
    model : FopdtModel
        The plant.
    sample_time_s : float
        Ts [s].
    """

    def __init__(self, model: FopdtModel, sample_time_s: float) -> None:
        self.model = model
        self.discrete = discretise(model, sample_time_s)
        self.sample_time_s = float(sample_time_s)

    def initial_state(self, u0_v: float = 0.0) -> PlantState:
        """Settled at ``u0_v``: y = K·u0 (:func:`initial_state`)."""
        return initial_state(self.discrete, u0_v, self.model.gain)

    def step(self, state: PlantState, u_v: float, load_v: float = 0.0) -> PlantState:
        """One sample under ``u_v + load_v`` (:func:`step`)."""
        return step(self.discrete, state, float(u_v) + float(load_v))

    def output_v(self, state: PlantState) -> float:
        """The output y at the instant [V]."""
        return float(state.y)

    def measure(self, state: PlantState, noise_v: float = 0.0) -> float:
        """y plus the sensor noise [V]."""
        return float(state.y) + float(noise_v)

    def steady_input_v(self, y_v: float) -> float:
        """y/K."""
        return float(y_v) / self.model.gain


class P2dState(NamedTuple):
    """The two lags' outputs [V] (the second is y) and the recent inputs, newest last."""

    x1: float
    x2: float
    u_hist: tuple


class P2dPlant:
    """A P2D model sampled exactly (fractional delay included) on the :class:`Plant` protocol.

    Over a sample the lags see u[k−d−1] for the first f·Ts and u[k−d] for the rest (as
    :func:`discretise`); both parts are integrated exactly by matrix exponentials.

    Parameters
    ----------
    model : P2dModel
        The plant.
    sample_time_s : float
        Ts [s].
    """

    def __init__(self, model: P2dModel, sample_time_s: float) -> None:
        if not sample_time_s > 0.0:
            raise ValueError(f"sample_time_s must be > 0, got {sample_time_s}")
        self.model = model
        self.sample_time_s = ts = float(sample_time_s)
        t1, t2 = model.lag1_s, model.lag2_s
        a = np.array([[-1.0 / t1, 0.0], [1.0 / t2, -1.0 / t2]])
        b = np.array([model.gain / t1, 0.0])
        ratio = model.dead_time_s / ts
        self.delay_samples = d = int(math.floor(ratio + 1e-12))
        f = max(0.0, ratio - d)
        phi_full, _ = zoh_matrices(a, b, ts)
        phi_new, gam_new = zoh_matrices(a, b, (1.0 - f) * ts)
        _, gam_old = zoh_matrices(a, b, f * ts)
        self._phi = phi_full
        self._g_new = gam_new
        self._g_old = phi_new @ gam_old  # the old input acts first, then decays over the rest
        self._hist_len = history_length(d)

    def initial_state(self, u0_v: float = 0.0) -> P2dState:
        """Settled at ``u0_v``: both lags at K·u0."""
        y0 = self.model.gain * float(u0_v)
        return P2dState(y0, y0, (float(u0_v),) * self._hist_len)

    def step(self, state: P2dState, u_v: float, load_v: float = 0.0) -> P2dState:
        """One sample under ``u_v + load_v``."""
        hist = state.u_hist[1:] + (float(u_v) + float(load_v),)
        u_new, u_old = delayed_inputs(hist, self.delay_samples)
        p, gn, go = self._phi, self._g_new, self._g_old
        x1 = p[0, 0] * state.x1 + p[0, 1] * state.x2 + gn[0] * u_new + go[0] * u_old
        x2 = p[1, 0] * state.x1 + p[1, 1] * state.x2 + gn[1] * u_new + go[1] * u_old
        return P2dState(float(x1), float(x2), hist)

    def output_v(self, state: P2dState) -> float:
        """The output y (the second lag) [V]."""
        return state.x2

    def measure(self, state: P2dState, noise_v: float = 0.0) -> float:
        """y plus the sensor noise [V]."""
        return state.x2 + float(noise_v)

    def steady_input_v(self, y_v: float) -> float:
        """y/K."""
        return float(y_v) / self.model.gain


def zoh_matrices(a: np.ndarray, b: np.ndarray, h_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ = e^(A·h) and Γ = ∫₀^h e^(A·s)·B ds: the exact sampling of dx/dt = A·x + B·u under a held u.

    Parameters
    ----------
    a : ndarray, shape (n, n)
        System matrix [1/s].
    b : ndarray, shape (n,) or (n, m)
        Input matrix.
    h_s : float
        Hold time [s], >= 0.

    Returns
    -------
    phi : ndarray, shape (n, n)
    gamma : ndarray, the shape of ``b``
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    b2 = b.reshape(a.shape[0], -1)
    n, m = b2.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b2
    e = expm(aug * float(h_s))
    return e[:n, :n], e[:n, n:].reshape(b.shape)


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (numpy only; small matrices).

    Parameters
    ----------
    a : ndarray, shape (n, n)

    Returns
    -------
    ndarray, shape (n, n)
    """
    a = np.asarray(a, dtype=float)
    norm = float(np.abs(a).sum(axis=1).max()) if a.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = a / float(2 ** squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 20):  # ||scaled|| <= 0.5: the remainder is below 1e-18
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result
