"""A linear-programming bound: what any set-point path can do for a given PID feedback.

Issue 19 asks one controller for the envelope's small steps on the K, T, L box (nominal ≤ 2 % and
settled by 0.3 s, corners ≤ 5 % and 0.6 s) *and* the paper's 0 → 200 RPM step settled by R times
its held-input limit on the 27-model grid. The search (``bench/envelope_level.py``) finds no point
of the 2-DOF PID family below R ≈ 6.5; this module asks the question of a much larger family, and
answers it exactly for each feedback.

The family: a PID feedback on the measurement, u = C_r·r − (Kp + Ki/s + Kd·s)·y, with *any* causal
linear set-point path C_r (set-point weights, filters, feedforward, a reference model: everything
the 2-DOF PID's b, c and lead-lag filter are special cases of). While nothing saturates, each
plant's step response is affine in C_r's impulse response, and on a horizon of n samples only its
first n taps matter, so an FIR of n taps represents every C_r exactly there. The targets are linear
inequalities in the taps (overshoot: y ≤ (1 + os)·step; settled: |y − step| ≤ 2 %·step from the
allowed sample on), so one LP per feedback gives the smallest common violation ε* of all of them:
ε* > 0 means no set-point path at all meets them with that feedback.

It is a relaxation (a bound, not a design): only the samples up to the horizon are judged, the
envelope's steps only at their smallest size, no margin (Ms) is asked, and the actuator is not
limited. A response that meets the targets in the real loop without saturating is a feasible point
of the LP; so where the LP is infeasible for every feedback, so is every such controller. What the
LP does not cover is a controller whose paper step *does* saturate; the search's best points do not
(``bench/envelope_bound.py`` prints their peak command).

Numpy and scipy (``scipy.optimize.linprog``, HiGHS) only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from servotune.design.envelope import EnvelopeTargets, box_corners, held_input_limit_s
from servotune.design.windows import robust_model_set
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import simulate_closed_loop

__all__ = ["BAND", "PrefilterBound", "StepRequirement", "feedback_responses", "grid_and_corners", "path_response",
           "prefilter_lp", "requirements_for"]

BAND = 0.02  # the ±2 % settling band of every target (servotune.design.metrics)
_LINEAR_V = 1e9  # the actuator range of the linear loop: never reached


@dataclass(frozen=True)
class StepRequirement:
    """One linear-regime target of one model: a unit step's response must stay at or below
    ``1 + overshoot_fraction`` (None: not judged) and inside ±2 % from ``settle_by_s`` on, its command
    within the LP's limit when ``command_limited``."""

    model_index: int
    settle_by_s: float
    overshoot_fraction: float | None
    label: str
    command_limited: bool = False  # its command is kept within ``prefilter_lp``'s command_limit_v

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_by_s) and self.settle_by_s >= 0.0):
            raise ValueError(f"settle_by_s must be a finite time >= 0, got {self.settle_by_s!r}")


@dataclass(frozen=True)
class PrefilterBound:
    """The LP's answer for one feedback.

    Attributes
    ----------
    gains : tuple of float
        (Kp, Ki [1/s], Kd [s]) of the feedback.
    violation : float
        ε*: the smallest common violation (fraction of the step) of every requirement; ≤ 0: some
        set-point path meets them all on the horizon. ``inf``: the loop is unstable on some model.
    binding : tuple of str
        The labels of the requirements with an active constraint at the optimum.
    taps : ndarray or None
        The optimal set-point path's impulse response [V/V per sample].
    """

    gains: tuple[float, float, float]
    violation: float
    binding: tuple[str, ...]
    taps: np.ndarray | None


def grid_and_corners(nominal: FopdtModel) -> tuple[list[FopdtModel], int, list[int]]:
    """The 27-model grid around ``nominal`` (K ±20 %, T ±20 %, L ±30 %), the nominal model's index
    in it and the indices of the box's 8 corners.

    Parameters
    ----------
    nominal : FopdtModel

    Returns
    -------
    (models, nominal_index, corner_indices)
    """
    models = robust_model_set(nominal)
    def distance(m: FopdtModel, c: FopdtModel) -> float:
        return abs(m.gain - c.gain) + abs(m.time_constant_s - c.time_constant_s) + abs(m.dead_time_s - c.dead_time_s)

    corners = [int(np.argmin([distance(m, c) for m in models])) for c in box_corners(nominal)]
    return models, models.index(nominal), corners


def requirements_for(models: Sequence[FopdtModel], nominal_index: int, corner_indices: Sequence[int],
                     ratio_level: float, sample_time_s: float = 0.01, u_limit_v: float = 10.0,
                     small_step_rpm: float = 10.0, paper_step_rpm: float = 200.0,
                     paper_overshoot_fraction: float | None = None) -> list[StepRequirement]:
    """The issue's linear-regime requirements on ``models``.

    Parameters
    ----------
    models : sequence of FopdtModel
        The 27-model grid (the nominal model and the box's corners among them).
    nominal_index : int
        The nominal model's index: the envelope's nominal targets on a small step.
    corner_indices : sequence of int
        The corners' indices: the robust targets on a small step.
    ratio_level : float
        R: the paper step settled by R × its held-input limit on every model.
    sample_time_s, u_limit_v : float
        Ts [s] and the actuator range ±u [V] of the held-input limits.
    small_step_rpm, paper_step_rpm : float
        The envelope's smallest step and the paper's step [RPM].
    paper_overshoot_fraction : float, optional
        Also bound the paper step's overshoot on every model (the robust design's 5 %).

    Returns
    -------
    list of StepRequirement
    """
    out = []
    for i, m in enumerate(models):
        limit = held_input_limit_s(m, 0.0, paper_step_rpm, sample_time_s, -u_limit_v, u_limit_v)
        if limit is None:
            raise ValueError(f"model {i}: the paper step cannot be held within ±{u_limit_v:g} V")
        out.append(StepRequirement(i, ratio_level * limit, paper_overshoot_fraction, f"paper step, model {i}",
                                   command_limited=True))
    for i, targets, name in [(nominal_index, EnvelopeTargets(), "nominal")] + \
            [(j, EnvelopeTargets.robust(), "corner") for j in corner_indices]:
        limit = held_input_limit_s(models[i], 0.0, small_step_rpm, sample_time_s, -u_limit_v, u_limit_v)
        assert limit is not None  # a small step is held whenever the paper step is
        out.append(StepRequirement(i, targets.settle_by_s(limit), targets.overshoot_percent / 100.0,
                                   f"{small_step_rpm:g} RPM step, {name} model {i}"))
    return out


def feedback_responses(gains: Sequence[float], models: Sequence[FopdtModel], n: int,
                       sample_time_s: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The unit-step responses of the linear loop with this PID feedback on each model.

    Parameters
    ----------
    gains : (Kp, Ki, Kd)
        The feedback, on the measurement (Kp > 0).
    models : sequence of FopdtModel
    n : int
        Samples (the step at sample 0).
    sample_time_s : float

    Returns
    -------
    (y_i, g, u_i, g_u) : ndarray, shape (len(models), n) each
        ``y_i``, ``u_i``: the output and the command when the set-point enters only through the
        integral (b = c = 0); ``g``, ``g_u``: the output and the command per volt of a step added
        to the command (the set-point path's unit step), all from rest. A set-point path with taps
        h gives ``y_i + h * g`` and ``u_i + h * g_u`` (convolutions).
    """
    kp, ki, kd = (float(v) for v in gains)
    if not kp > 0.0:
        raise ValueError(f"Kp must be > 0 (the set-point path is read through b), got {kp!r}")
    # The scenario's levels are in RPM: a 1 V step is RPM_PER_VOLT of them.
    scenario = Scenario("unit step", n * sample_time_s, ((0.0, RPM_PER_VOLT),))
    ys, us = [], []
    for b in (0.0, 1.0):
        # b = 1 adds Kp·r to the command: the difference of the two runs is Kp times the unit path.
        ctrl = PidController(kp, ki, kd, sample_time_s, -_LINEAR_V, _LINEAR_V, setpoint_weight_p=b,
                             setpoint_weight_d=0.0, anti_windup="none")
        res = simulate_closed_loop(ctrl, list(models), scenario, u_min_v=-_LINEAR_V, u_max_v=_LINEAR_V)
        ys.append(np.atleast_2d(res.y_v)[:, :n])
        us.append(np.atleast_2d(res.u_v)[:, :n])
    return ys[0], (ys[1] - ys[0]) / kp, us[0], (us[1] - us[0]) / kp


def _gains(gains: Sequence[float]) -> tuple[float, float, float]:
    kp, ki, kd = (float(v) for v in gains)
    return kp, ki, kd


def _toeplitz(g: np.ndarray) -> np.ndarray:
    """Lower-triangular convolution matrix: (G h)[k] = Σ_j g[k − j]·h[j]."""
    n = g.size
    idx = np.arange(n)[:, None] - np.arange(n)[None, :]
    return np.where(idx >= 0, g[np.clip(idx, 0, n - 1)], 0.0)


def prefilter_lp(gains: Sequence[float], models: Sequence[FopdtModel], requirements: Sequence[StepRequirement],
                 horizon_s: float = 3.0, sample_time_s: float = 0.01, thin_after_s: float = 1.5,
                 thin_every: int = 5, command_limit_v: float | None = None,
                 path_length_s: float | None = None) -> PrefilterBound:
    """ε*, the smallest common violation of ``requirements`` over every set-point path (an LP).

    Parameters
    ----------
    gains : (Kp, Ki, Kd)
        The PID feedback.
    models : sequence of FopdtModel
    requirements : sequence of StepRequirement
        On ``models`` (by index), for a unit (1 V, 200 RPM) step.
    horizon_s : float
        The judged horizon [s]; the FIR has as many taps as it has samples.
    sample_time_s : float
    thin_after_s, thin_every : float, int
        After ``thin_after_s`` only every ``thin_every``-th sample is judged (fewer rows: still a
        relaxation, so still a bound).
    command_limit_v : float, optional
        Also keep the command of every ``command_limited`` requirement (the paper step) within
        ±this [V]: the LP then covers exactly the controllers that do not saturate there.
    path_length_s : float, optional
        Only the path's first taps over this time may be non-zero (its step response is constant
        after): a path a controller can hold, judged over the whole horizon. This restricts the
        family, so the answer is then a design, not a bound.

    Returns
    -------
    PrefilterBound
    """
    from scipy.optimize import linprog

    n = int(round(horizon_s / sample_time_s))
    y_i, g, u_i, g_u = feedback_responses(gains, models, n, sample_time_s)
    if not (np.all(np.isfinite(y_i)) and np.all(np.isfinite(g))) or np.max(np.abs(g[:, -n // 4:])) > 1e3:
        return PrefilterBound(_gains(gains), math.inf, ("unstable",), None)
    m = n if path_length_s is None else min(n, max(1, int(round(path_length_s / sample_time_s))))
    k = np.arange(n)
    judged = (k * sample_time_s <= thin_after_s + 1e-9) | (k % thin_every == 0)
    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []
    labels: list[str] = []

    def add(a_rows: np.ndarray, b_rows: np.ndarray, label: str, slack: bool = True) -> None:
        # a·h − ε ≤ b (``slack``: the row shares the violation ε; else a hard row)
        rows.append(np.hstack([a_rows, -np.ones((a_rows.shape[0], 1)) if slack else np.zeros((a_rows.shape[0], 1))]))
        rhs.append(b_rows)
        labels.extend([label] * a_rows.shape[0])

    for req in requirements:
        big = _toeplitz(g[req.model_index])[:, :m]
        y0 = y_i[req.model_index]
        first = int(math.floor(req.settle_by_s / sample_time_s + 1e-9))
        band = judged & (k >= first)
        add(big[band], 1.0 + BAND - y0[band], req.label)
        add(-big[band], -(1.0 - BAND) + y0[band], req.label)
        if req.overshoot_fraction is not None:
            add(big[judged], 1.0 + req.overshoot_fraction - y0[judged], req.label)
        if req.command_limited and command_limit_v is not None:
            big_u = _toeplitz(g_u[req.model_index])[:, :m]
            add(big_u, command_limit_v - u_i[req.model_index], req.label + " command", slack=False)
            add(-big_u, command_limit_v + u_i[req.model_index], req.label + " command", slack=False)
    a, b = np.vstack(rows), np.concatenate(rhs)
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    res = linprog(cost, A_ub=a, b_ub=b, bounds=[(-1e4, 1e4)] * m + [(-1.0, None)], method="highs")
    if res.status == 2:  # only the hard command rows can make it infeasible
        return PrefilterBound(_gains(gains), math.inf, ("command limit",), None)
    if res.status != 0:
        raise RuntimeError(f"the prefilter LP did not solve: {res.message}")
    slack_left = b - a @ res.x
    active = sorted({lab for lab, sl in zip(labels, slack_left, strict=True) if sl <= 1e-7})
    taps = np.zeros(n)
    taps[:m] = res.x[:-1]
    return PrefilterBound(_gains(gains), float(res.x[-1]), tuple(active), taps)


def path_response(taps: np.ndarray, gains: Sequence[float], model: FopdtModel,
                  sample_time_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The unit-step output and command of the loop with the set-point path ``taps`` on ``model``.

    Parameters
    ----------
    taps : ndarray
        The set-point path's impulse response (one tap per sample).
    gains : (Kp, Ki, Kd)
    model : FopdtModel
    sample_time_s : float

    Returns
    -------
    (y, u) : ndarray
        Per volt of step.
    """
    y_i, g, u_i, g_u = feedback_responses(gains, [model], taps.size, sample_time_s)
    return y_i[0] + _toeplitz(g[0]) @ taps, u_i[0] + _toeplitz(g_u[0]) @ taps
