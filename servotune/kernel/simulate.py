"""Closed-loop simulation at the controller's sample time on a sampled plant (numpy only).

One sample k, in this order (the runtime's simulated backend follows the same order, so that
``servotune run --backend sim`` and ``servotune simulate`` agree):

1. measure y[k] (plus noise, if any);
2. ``u[k], state = controller.step(state, r[k], y_meas)``; clip u[k] to [u_min, u_max];
3. the plant advances one sample with u[k] + load[k] held (the load is input-referred).

The plant is any :class:`servotune.kernel.plant.Plant`: the exact zero-order-hold discretisation of
an FOPDT (:mod:`servotune.kernel.plant`, fractional dead time included), a P2D, or the physical
CE110 of :mod:`servotune.kernel.motor`; the controller reads the plant's ``measure`` (for the motor:
tacho filter, ripple and ADC) and the response holds its true ``output_v``. Many FOPDT plants run at
once (different K, T, L, hence different whole-sample delays) for Monte-Carlo: the past inputs live
in one ring buffer as long as the longest delay needs, and each plant reads it at its own offset.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, TypeAlias

import numpy as np
import numpy.typing as npt

from servotune.kernel.contract import Controller
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel, P2dModel
from servotune.kernel.motor import Ce110Motor, MotorPlant
from servotune.kernel.plant import (
    DiscreteFopdt,
    FopdtPlant,
    P2dPlant,
    Plant,
    delayed_inputs,
    discretise,
    fopdt_next,
)
from servotune.kernel.saturation import FLOATS, clip

# What the simulator runs as one plant: a model (sampled here) or a sampled plant.
PlantLike: TypeAlias = FopdtModel | P2dModel | Ce110Motor | Plant


class ScenarioSignals(Protocol):
    """What the simulator reads of a scenario (:class:`servotune.kernel.scenarios.Scenario` has it;
    so does a measured set-point replayed by ``servotune.design.validation``)."""

    def time_s(self, sample_time_s: float) -> np.ndarray: ...

    def reference_v(self, sample_time_s: float) -> np.ndarray: ...

    def load_v(self, sample_time_s: float) -> np.ndarray: ...


@dataclass(frozen=True)
class ClosedLoopResponse:
    """A simulated run, every signal at the sample instants.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Sample instants [s].
    r_v : ndarray, shape (n,)
        Set-point [tacho V].
    y_v : ndarray, shape (n,) or (n_models, n)
        True plant output at each instant, before noise [tacho V].
    u_v : ndarray, same shape as ``y_v``
        Actuator command after clipping [V] (the load is not included).
    load_v : ndarray, shape (n,) or same as ``y_v``
        Input-referred load [V].
    y_meas_v : ndarray or None
        What the controller read (noise, and for a physical plant its sensor, included); None
        for the FOPDT paths, where it is ``y_v`` plus the noise.
    """

    t_s: np.ndarray
    r_v: np.ndarray
    y_v: np.ndarray
    u_v: np.ndarray
    load_v: np.ndarray
    y_meas_v: np.ndarray | None = None

    @property
    def y_rpm(self) -> np.ndarray:
        return self.y_v * RPM_PER_VOLT

    @property
    def r_rpm(self) -> np.ndarray:
        return self.r_v * RPM_PER_VOLT


def _plant_arrays(models: Sequence[FopdtModel], sample_time_s: float):
    plants = [discretise(m, sample_time_s) for m in models]
    a = np.array([p.a for p in plants])
    b_new = np.array([p.b_new for p in plants])
    b_old = np.array([p.b_old for p in plants])
    d = np.array([p.delay_samples for p in plants], dtype=int)
    return a, b_new, b_old, d, max(p.buffer_length for p in plants)


def as_plant(model: FopdtModel | P2dModel | Ce110Motor | Plant, sample_time_s: float) -> Plant:
    """The sampled :class:`~servotune.kernel.plant.Plant` of a model (a plant is returned as it is).

    Parameters
    ----------
    model : FopdtModel, P2dModel, Ce110Motor or Plant
        The model.
    sample_time_s : float
        Ts [s]; a plant given as such must have this sample time.

    Returns
    -------
    Plant
        ``FopdtPlant``, ``P2dPlant`` or ``MotorPlant``.
    """
    if isinstance(model, FopdtModel):
        return FopdtPlant(model, sample_time_s)
    if isinstance(model, P2dModel):
        return P2dPlant(model, sample_time_s)
    if isinstance(model, Ce110Motor):
        return MotorPlant(model, sample_time_s)
    if isinstance(model, Plant):
        if abs(model.sample_time_s - sample_time_s) > 1e-12 * max(sample_time_s, 1.0):
            raise ValueError(f"the plant is sampled at {model.sample_time_s} s, the loop at {sample_time_s} s")
        return model
    raise TypeError(f"not a plant or a model: {type(model).__name__}")


def simulate_closed_loop(controller: Controller,
                         model_or_models: FopdtModel | P2dModel | Ce110Motor | Plant | Sequence[FopdtModel],
                         scenario: ScenarioSignals, sample_time_s: float | None = None,
                         u_min_v: float = -10.0, u_max_v: float = 10.0, noise_rpm: float = 0.0,
                         seed: int | None = None, load_v: npt.ArrayLike | None = None,
                         initial_output_v: float = 0.0) -> ClosedLoopResponse:
    """Run ``controller`` in closed loop with one plant or many over ``scenario``.

    Parameters
    ----------
    controller : object with ``initial_state`` and ``step``
        Any controller on the step contract of :mod:`servotune.kernel.contract`.
    model_or_models : FopdtModel, P2dModel, Ce110Motor, Plant, or sequence of FopdtModel
        One plant (signals of shape (n,)) or several FOPDT plants simulated at once (shape
        (n_models, n)). A P2D, a physical motor or any ``Plant`` runs through
        :func:`run_plant_loop`; an FOPDT through the fast float loop :func:`run_single_loop`.
    scenario : Scenario or ScenarioSignals
        Set-point and load schedules.
    sample_time_s : float, optional
        Ts [s]; defaults to the controller's, and must equal it if given (the controller's
        discrete law is built for its own Ts).
    u_min_v, u_max_v : float
        Actuator range [V].
    noise_rpm : float
        Standard deviation of white measurement noise [RPM], 0 for none. One plant: the n
        normal draws are taken at once before the run; many plants: n_models draws per sample.
    seed : int, optional
        Seed of the noise generator (reproducible runs).
    load_v : array-like, optional
        Input-referred load [V] replacing the scenario's schedule: shape (n,) or, for many
        plants, (n_models, n).
    initial_output_v : float
        Steady state before t = 0: every plant at this output with the input y0/K that holds
        it, and the controller started bumplessly there with r = y0 (0: from rest).

    Returns
    -------
    ClosedLoopResponse
        From rest (y = 0, u = 0) unless ``initial_output_v`` says otherwise.
    """
    ts = controller.sample_time_s if sample_time_s is None else float(sample_time_s)
    if abs(ts - controller.sample_time_s) > 1e-12 * max(ts, 1.0):
        raise ValueError(f"sample_time_s {ts} differs from the controller's {controller.sample_time_s}")
    if not u_min_v < u_max_v:
        raise ValueError("u_min_v must be < u_max_v")
    if noise_rpm < 0.0:
        raise ValueError("noise_rpm must be >= 0")
    if isinstance(model_or_models, FopdtPlant):
        model_or_models = model_or_models.model  # the same recursion, on the fast path
    if not isinstance(model_or_models, FopdtModel) and (
            isinstance(model_or_models, (P2dModel, Ce110Motor)) or isinstance(model_or_models, Plant)):
        return _simulate_plant(controller, as_plant(model_or_models, ts), scenario, u_min_v, u_max_v, noise_rpm,
                               seed, load_v, initial_output_v)
    single = isinstance(model_or_models, FopdtModel)
    models: list[FopdtModel] = [model_or_models] if isinstance(model_or_models, FopdtModel) else list(model_or_models)
    if not models:
        raise ValueError("no model to simulate")
    n_models = len(models)
    t = scenario.time_s(ts)
    n = t.size
    r = scenario.reference_v(ts)
    load = scenario.load_v(ts) if load_v is None else np.asarray(load_v, dtype=float)
    if load.shape not in ((n,), (n_models, n)) or (single and load.shape != (n,)):
        raise ValueError(f"load_v must have shape ({n},) or ({n_models}, {n}), got {load.shape}")
    load_2d = np.broadcast_to(load, (n_models, n))

    a, b_new, b_old, d, m = _plant_arrays(models, ts)
    y0 = float(initial_output_v)
    u0 = y0 / np.array([model.gain for model in models])  # the input that holds y0 (before the load)
    rng = np.random.default_rng(seed)
    noise_v = noise_rpm / RPM_PER_VOLT
    y_out = np.empty((n_models, n))
    u_out = np.empty((n_models, n))

    if single:
        # Plain floats: a numpy array of one element would cost more than it saves.
        noise = noise_v * rng.standard_normal(n) if noise_v > 0.0 else None
        run_single_loop(controller, discretise(models[0], ts), r, load_2d[0], noise, u_min_v, u_max_v,
                        y0, float(u0[0]), y_out[0], u_out[0])
        return ClosedLoopResponse(t, r, y_out[0], u_out[0], load)

    # Ring buffer of plant inputs (u + load): slot k % m holds the input of sample k; a plant
    # with delay d reads slots k−d and k−d−1. Before the start it holds the steady input.
    buffer = np.tile(u0, (m, 1))
    cols = np.arange(n_models)
    y = np.full(n_models, y0)
    # Steady before t = 0 with r = y0, so a set-point change at the first sample acts as a step.
    state = controller.initial_state(np.full(n_models, y0), y.copy(), u0.copy())
    for k in range(n):
        y_out[:, k] = y
        y_meas = y + noise_v * rng.standard_normal(n_models) if noise_v > 0.0 else y
        u, state = controller.step(state, r[k], y_meas)
        u = clip(u, u_min_v, u_max_v)
        u_out[:, k] = u
        buffer[k % m] = u + load_2d[:, k]
        y = fopdt_next(a, b_new, b_old, y, buffer[(k - d) % m, cols], buffer[(k - d - 1) % m, cols])
    return ClosedLoopResponse(t, r, y_out, u_out, load if load.ndim == 2 else load.copy())


def run_single_loop(controller: Controller, plant: DiscreteFopdt, r_v: np.ndarray, load_v: np.ndarray,
                    noise_v: np.ndarray | None, u_min_v: float, u_max_v: float, y0_v: float, u0_v: float,
                    y_out: np.ndarray, u_out: np.ndarray) -> None:
    """The closed loop of one plant in plain floats, in the order of the module docstring.

    Parameters
    ----------
    controller : object on the step contract
        ``initial_state(r, y, u)`` and ``step(state, r, y) -> (u, state)``; started bumplessly
        with r = y = y0 and the command u0.
    plant : DiscreteFopdt
        The sampled plant.
    r_v, load_v : ndarray, shape (n,)
        Set-point [V] and input-referred load [V] at each sample.
    noise_v : ndarray, shape (n,), or None
        Measurement noise added to what the controller reads [V]; None for none.
    u_min_v, u_max_v : float
        Actuator range [V] (the command is clipped to it).
    y0_v, u0_v : float
        The steady state before the start: output [V] and the input that holds it [V].
    y_out, u_out : ndarray, shape (n,)
        Filled with the true output at each instant (before noise) and the clipped command.

    Returns
    -------
    None
        The results are written into ``y_out`` and ``u_out``.
    """
    n = r_v.size
    d = plant.delay_samples
    a, b_new, b_old = plant.a, plant.b_new, plant.b_old
    # plant inputs u[k−d−1] … u[k], oldest first (appending drops the oldest)
    hist = collections.deque([u0_v] * plant.buffer_length, maxlen=plant.buffer_length)
    # Python floats throughout: indexing numpy arrays per sample costs more than the arithmetic.
    noise = [0.0] * n if noise_v is None else np.asarray(noise_v, dtype=float).tolist()
    ys, us = [], []
    y = y0_v
    state = controller.initial_state(y0_v, y0_v, u0_v)
    for r, load, e in zip(np.asarray(r_v, dtype=float).tolist(), np.asarray(load_v, dtype=float).tolist(), noise):
        ys.append(y)
        u, state = controller.step(state, r, y + e)
        u = clip(float(u), u_min_v, u_max_v, ops=FLOATS)
        us.append(u)
        hist.append(u + load)
        y = fopdt_next(a, b_new, b_old, y, *delayed_inputs(hist, d))
    y_out[:] = ys
    u_out[:] = us


def _simulate_plant(controller: Controller, plant: Plant, scenario: ScenarioSignals, u_min_v: float, u_max_v: float,
                    noise_rpm: float, seed: int | None, load_v: npt.ArrayLike | None,
                    initial_output_v: float) -> ClosedLoopResponse:
    ts = plant.sample_time_s
    t = scenario.time_s(ts)
    n = t.size
    r = scenario.reference_v(ts)
    load = scenario.load_v(ts) if load_v is None else np.asarray(load_v, dtype=float)
    if load.shape != (n,):
        raise ValueError(f"load_v must have shape ({n},), got {load.shape}")
    rng = np.random.default_rng(seed)
    noise_v = noise_rpm / RPM_PER_VOLT
    noise = noise_v * rng.standard_normal(n) if noise_v > 0.0 else None
    y0 = float(initial_output_v)
    y_out, u_out, y_meas = np.empty(n), np.empty(n), np.empty(n)
    run_plant_loop(controller, plant, r, load, noise, u_min_v, u_max_v, y0, plant.steady_input_v(y0) if y0 else 0.0,
                   y_out, u_out, y_meas)
    return ClosedLoopResponse(t, r, y_out, u_out, load, y_meas)


def run_plant_loop(controller: Controller, plant: Plant, r_v: np.ndarray, load_v: np.ndarray,
                   noise_v: np.ndarray | None, u_min_v: float, u_max_v: float, y0_v: float, u0_v: float,
                   y_out: np.ndarray, u_out: np.ndarray, y_meas_out: np.ndarray | None = None) -> None:
    """The closed loop of any :class:`~servotune.kernel.plant.Plant`, in the order of the module docstring.

    Parameters
    ----------
    controller : object on the step contract
        Started bumplessly with r = y = y0 and the command u0.
    plant : Plant
        The sampled plant, started at ``plant.initial_state(u0_v)``.
    r_v, load_v : ndarray, shape (n,)
        Set-point [V] and input-referred load [V] at each sample.
    noise_v : ndarray, shape (n,), or None
        Sensor noise passed to ``plant.measure`` [V]; None for none.
    u_min_v, u_max_v : float
        Actuator range [V].
    y0_v, u0_v : float
        The operating point before the start: output [V] and the command that holds it [V].
    y_out, u_out : ndarray, shape (n,)
        Filled with the true output (``plant.output_v``) and the clipped command.
    y_meas_out : ndarray, shape (n,), optional
        Filled with what the controller read.

    Returns
    -------
    None
        The results are written into the output arrays.
    """
    n = r_v.size
    noise = [0.0] * n if noise_v is None else np.asarray(noise_v, dtype=float).tolist()
    state = plant.initial_state(u0_v)
    c_state = controller.initial_state(y0_v, y0_v, u0_v)
    ys, us, ms = [], [], []
    for r, load, e in zip(np.asarray(r_v, dtype=float).tolist(), np.asarray(load_v, dtype=float).tolist(), noise):
        ys.append(plant.output_v(state))
        y_meas = plant.measure(state, e)
        ms.append(y_meas)
        u, c_state = controller.step(c_state, r, y_meas)
        u = clip(float(u), u_min_v, u_max_v, ops=FLOATS)
        us.append(u)
        state = plant.step(state, u, load)
    y_out[:] = ys
    u_out[:] = us
    if y_meas_out is not None:
        y_meas_out[:] = ms


def simulate_open_loop(plant: Plant, u_v: npt.ArrayLike, u0_v: float | None = None, noise_rpm: float = 0.0,
                       seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The response of ``plant`` to the held command sequence ``u_v``: true output and sensor reading.

    Parameters
    ----------
    plant : Plant
        The sampled plant.
    u_v : array_like, shape (n,)
        Command held over each sample [V].
    u0_v : float, optional
        The plant starts settled at this command (default ``u_v[0]``).
    noise_rpm : float
        White sensor noise [RPM], passed to ``plant.measure``.
    seed : int, optional
        Seed of the noise.

    Returns
    -------
    y_v : ndarray, shape (n,)
        The true output at each instant, before ``u_v[k]`` acts [V].
    y_meas_v : ndarray, shape (n,)
        What the sensor read at each instant [V].
    """
    u = np.asarray(u_v, dtype=float)
    if noise_rpm < 0.0:
        raise ValueError("noise_rpm must be >= 0")
    noise = (noise_rpm / RPM_PER_VOLT) * np.random.default_rng(seed).standard_normal(u.size) if noise_rpm else \
        np.zeros(u.size)
    state = plant.initial_state(float(u[0]) if u0_v is None else float(u0_v))
    y, y_meas = np.empty(u.size), np.empty(u.size)
    for k, (uk, e) in enumerate(zip(u.tolist(), noise.tolist())):
        y[k] = plant.output_v(state)
        y_meas[k] = plant.measure(state, e)
        state = plant.step(state, uk)
    return y, y_meas
