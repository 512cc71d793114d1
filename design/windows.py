"""The model set and the scenario events a design is judged on, as the optimiser sees them (numpy only).

:func:`robust_model_set` is the 3×3×3 grid around a model; the events are the distinct segments
of the paper's scenarios (:mod:`servotune.kernel.scenarios`) in volts; a window (:class:`WindowSpec`) is
one event for one model from the steady state before it, with what both the exact numpy loop
(:mod:`servotune.design.exact_loop`) and the CasADi loop (:mod:`servotune.design._casadi`) need. Targets are set by
:mod:`servotune.design.problem`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from servotune.kernel.errors import InputError
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.pidnn import integral_need, rest_nets
from servotune.kernel.plant import DiscreteFopdt
from servotune.kernel.scenarios import make_scenario

BAND_FRACTION = 0.02  # the ±2 % settling band of servotune.design.metrics
SCENARIOS = ("step", "profile", "load")


DEFAULT_SPREADS = {"K": 0.2, "T": 0.2, "L": 0.3}


def robust_model_set(model: FopdtModel, ci95: dict | None = None,
                     spreads: dict | None = None) -> list[FopdtModel]:
    """The 3×3×3 grid of models a robust design must hold for.

    Parameters
    ----------
    model : FopdtModel
        The nominal model (the grid's centre).
    ci95 : dict, optional
        The ``ci95`` of a model file: ``{"K": [lo, hi], "T": [lo, hi], "L": [lo, hi]}`` (any
        subset). Each given interval replaces the spread of that parameter by
        {lo, nominal, hi}.
    spreads : dict, optional
        Relative spreads {"K": 0.2, "T": 0.2, "L": 0.3} (any subset; the default for the rest):
        each parameter takes {(1 − spread)·nominal, nominal, (1 + spread)·nominal}.

    Returns
    -------
    list of FopdtModel
        27 models (fewer if an interval collapses to a point), the nominal one among them.
    """
    given = dict(spreads or {})
    if any(k not in DEFAULT_SPREADS or not (isinstance(v, (int, float)) and 0.0 <= v < 1.0)
           for k, v in given.items()):
        raise InputError(f"spreads must map K/T/L to fractions in [0, 1), got {given!r}")
    spreads = {**DEFAULT_SPREADS, **given}
    nominal = {"K": model.gain, "T": model.time_constant_s, "L": model.dead_time_s}
    levels = {}
    for key, spread in spreads.items():
        centre = nominal[key]
        if ci95 is not None and key in ci95:
            interval = ci95[key]
            if not (isinstance(interval, (list, tuple)) and len(interval) == 2
                    and all(isinstance(v, (int, float)) and math.isfinite(v) for v in interval)
                    and interval[0] <= interval[1]):
                raise InputError(f"ci95['{key}'] must be [low, high] with low <= high, got {interval!r}")
            values = [float(interval[0]), centre, float(interval[1])]
        else:
            values = [centre * (1.0 - spread), centre, centre * (1.0 + spread)]
        levels[key] = sorted(set(values))
    if any(v <= 0.0 for v in levels["T"]):
        raise InputError(f"the model set needs T > 0 everywhere, got T levels {levels['T']}")
    if any(v * model.gain <= 0.0 for v in levels["K"]):
        raise InputError(f"the model set's K levels {levels['K']} change sign: no fixed controller "
                         "can be robust to that")
    levels["L"] = [max(0.0, v) for v in levels["L"]]
    return [FopdtModel(k, t, dt) for k in levels["K"] for t in levels["T"] for dt in levels["L"]]


# ---------------------------------------------------------------------------------------------
# Windows


@dataclass(frozen=True)
class ScenarioEvent:
    """One scenario event as the optimiser sees it (volts)."""

    name: str
    r0_v: float
    r1_v: float
    load0_v: float
    load1_v: float
    duration_s: float = 0.0  # of the scenario segment that starts with this event
    # "scenario": one of the paper's events (its target moves with the search's level);
    # "envelope": a step of the operating envelope, held to a fixed target (servotune.design.envelope).
    role: str = "scenario"


def _events(load_v: float) -> list[ScenarioEvent]:
    """The distinct segments of the paper's scenarios, from :mod:`servotune.kernel.scenarios`."""
    out, seen = [], set()
    for name in SCENARIOS:
        scenario = make_scenario(name, load_v) if name == "load" else make_scenario(name)
        load = 0.0
        for seg in scenario.segments():
            if seg.kind == "load":
                ev = ScenarioEvent("load", seg.to_rpm / RPM_PER_VOLT, seg.to_rpm / RPM_PER_VOLT, load,
                                   load + seg.load_step_v, seg.end_s - seg.start_s)
                load += seg.load_step_v
            else:
                ev = ScenarioEvent(seg.name, seg.from_rpm / RPM_PER_VOLT, seg.to_rpm / RPM_PER_VOLT, load, load,
                                   seg.end_s - seg.start_s)
            key = (ev.r0_v, ev.r1_v, ev.load0_v, ev.load1_v)
            if key not in seen:
                seen.add(key)
                out.append(ev)
    return out


def rest_points(models: Sequence[FopdtModel], load_v: float) -> tuple:
    """Every (r [V], u [V]) steady state the scenarios visit, for every model."""
    points = set()
    for m in models:
        for ev in _events(load_v):
            points.add((ev.r0_v, ev.r0_v / m.gain - ev.load0_v))
            points.add((ev.r1_v, ev.r1_v / m.gain - ev.load1_v))
    return tuple(sorted(points))


def can_rest(weights: np.ndarray, holds: tuple, limits: tuple) -> np.ndarray:
    """Which candidates' I neuron can hold every rest point (|z| <= 1)."""
    w = np.asarray(weights, dtype=float)
    cols = w.T
    ok = np.ones(w.shape[0], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for r_v, u_v in holds:
            z = integral_need(cols, rest_nets(cols, r_v, limits[0])[0], u_v / limits[1]) / cols[7]
            ok &= np.abs(z) <= 1.0
    return ok


@dataclass(frozen=True)
class WindowSpec:
    """A window with everything both the numpy and the CasADi loop need."""

    event: ScenarioEvent
    model_index: int
    plant: DiscreteFopdt
    gain: float
    n_samples: int
    settle_k: int | None  # the optimiser's aim: settled from this sample on
    band: float  # half-width of the band in units of the window's scale
    scale_v: float  # |Δr|, or K·|Δload| for a load window
    overshoot_max: float | None
    weight: float
    target_k: int | None = None  # the target the exact-loop score measures against
    overshoot_target: float | None = None
    sse_samples: int = 0  # > 0: also simulate this many samples (the whole segment) and score its sse
    # > 0: from sample tail_k on, |e| must also stay within tail_band (in the window's scale): the
    # envelope's steady-state error, tighter than the settling band on large steps.
    tail_band: float = 0.0
    tail_k: int = 0

