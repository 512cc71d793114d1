"""The designed set-point path: the LP bound of :mod:`servotune.design.prefilter_bound` made a controller.

For a PID feedback on the measurement, the LP of ``prefilter_lp`` finds the FIR set-point path that
meets, with the largest common margin, the envelope's smallest step on the nominal model (≤ 2 %,
settled by 0.3 s) and on the box's corners (≤ 5 %, 0.6 s) *and* the paper's 200 RPM step on every
model of the robust set settled by R × its held-input limit, its command within the actuator's
range. While the loop stays linear, every step of any size has that same shape, so the small-step
targets hold at every size; :class:`servotune.kernel.path_pid.PathPidController`'s reference
governor keeps the loop linear on the large ones.

The feedback is not searched here (each LP takes seconds): it is a rule scaled to the model,
from ``bench/envelope_bound.py``'s search over feedbacks with the design's own sensitivity bounds
(Ms ≤ 2 nominal, ≤ 4 on the corners): Kp = 0.565·T/(K·L), Ti = 1.04·TΣ, Td = 0.021·TΣ (on the
CE110 Kp 8.26, Ki 16.7 1/s, Kd 0.082 s, where any path reaches R = 3.4). Its integral is weaker
than the 2-DOF PID's: the path, not the integral, gives the set-point response, and a weak
integral leaves the long-delay corners their margin. When the rule's feedback misses the bounds
or the LP at R, a few neighbours are tried and the best kept; the result says what it reached.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from servotune.design.envelope import (
    Envelope,
    EnvelopeTargets,
    check_envelope,
    held_input_limit_s,
    simulate_steps,
)
from servotune.design.margins import pid_ms
from servotune.design.prefilter_bound import path_response, prefilter_lp, requirements_for
from servotune.design.problem import MS_MAX_CORNER, MS_MAX_NOMINAL, ROBUST_OVERSHOOT_TARGET
from servotune.kernel.model import FopdtModel
from servotune.kernel.path_pid import PathPidController

__all__ = ["PATH_LEVELS", "PathDesign", "box_corner_indices", "design_path_pid", "path_controller",
           "path_feedback_rule", "path_verification"]

# The paper step's ratio levels R tried, best first: below the 5.0, so that the exact loop
# (which the LP judges only on its horizon's samples) keeps a margin.
PATH_LEVELS = (4.5, 4.75, 5.0)
PATH_LENGTH_S = 1.0  # the path's taps are non-zero for this long (its step response is held after)
GOVERNOR_HORIZON_S = 4.0  # the governor predicts the command this far (the loop has settled by then)
# The paper step's command within this fraction of the range, so that the governor (at the full
# range) never holds back the step the path was designed for.
COMMAND_FRACTION = 0.98
TRACKING_TI = 2.5  # back-calculation Kt = this / Ti (bench: 5 1/s on the CE110 against 20)
# The LP's rows: every sample to 1.5 s (the path acts for 1 s), then every 5th to 3 s, where only the loop
# itself still moves (a relaxation: with every 20th after 0.8 s, the LP hid a 15 % overshoot at 0.82 s).
LP_HORIZON_S, LP_THIN_AFTER_S, LP_THIN_EVERY = 3.0, 1.5, 5
_NEIGHBOURS = ((1.0, 1.0, 1.0), (1.0, 0.8, 1.0), (0.9, 1.0, 1.0), (1.0, 1.25, 1.0), (1.1, 0.8, 1.0))


@dataclass(frozen=True)
class PathDesign:
    """What :func:`design_path_pid` found.

    Attributes
    ----------
    controller : PathPidController
    level : float
        The ratio level R of the paper step the path was designed for.
    violation : float
        The LP's ε* at that level (≤ 0: every linear-regime target met on its samples).
    binding : tuple of str
        The LP's active requirements.
    ms_nominal, ms_worst_corner : float
        The feedback's sensitivity peaks.
    tried : tuple of dict
        Every feedback and level tried, with its ε*.
    """

    controller: PathPidController
    level: float
    violation: float
    binding: tuple[str, ...]
    ms_nominal: float
    ms_worst_corner: float
    tried: tuple[dict, ...]

    def to_dict(self) -> dict:
        return {"level": self.level, "violation": self.violation, "binding": list(self.binding),
                "ms_nominal": self.ms_nominal, "ms_worst_corner": self.ms_worst_corner, "tried": list(self.tried)}


def path_feedback_rule(model: FopdtModel) -> tuple[float, float, float]:
    """(Kp, Ki [1/s], Kd [s]) of the path design's feedback for ``model`` (module docstring).

    Parameters
    ----------
    model : FopdtModel
        K > 0, L > 0.

    Returns
    -------
    tuple of float
    """
    t_sum = model.time_constant_s + model.dead_time_s
    kp = 0.565 * model.time_constant_s / (model.gain * max(model.dead_time_s, 1e-3))
    return kp, kp / (1.04 * t_sum), kp * 0.021 * t_sum


def box_corner_indices(models: Sequence[FopdtModel]) -> list[int]:
    """The indices of the models at a corner of the set's K, T, L box (each at its set's min or max).

    Parameters
    ----------
    models : sequence of FopdtModel

    Returns
    -------
    list of int
    """
    params = np.array([[m.gain, m.time_constant_s, m.dead_time_s] for m in models])
    lo, hi = params.min(axis=0), params.max(axis=0)
    at_edge = np.isclose(params, lo) | np.isclose(params, hi)
    return [i for i in range(len(models)) if bool(np.all(at_edge[i]))]


def design_path_pid(model: FopdtModel, models: Sequence[FopdtModel], sample_time_s: float = 0.01,
                    u_min_v: float = -10.0, u_max_v: float = 10.0, levels: Sequence[float] = PATH_LEVELS,
                    gains: Sequence[float] | None = None, progress=None) -> PathDesign:
    """The path PID for ``model`` over the robust set ``models`` (module docstring).

    Parameters
    ----------
    model : FopdtModel
        The nominal model (K > 0); added to ``models`` when missing.
    models : sequence of FopdtModel
        The robust set (the 27-model grid): the paper step on each, the small step on its corners.
    sample_time_s : float
    u_min_v, u_max_v : float
        Actuator range [V] (symmetric ranges are what the governor assumes: ±min(|u_min|, u_max)).
    levels : sequence of float
        Ratio levels R to try, best first: the first one the LP meets is taken.
    gains : (Kp, Ki, Kd), optional
        The feedback; None: :func:`path_feedback_rule` and its neighbours.
    progress : callable, optional
        Progress lines.

    Returns
    -------
    PathDesign
    """
    models = list(models) if model in models else [model, *models]
    ni = models.index(model)
    corners = [i for i in box_corner_indices(models) if i != ni]
    u_lim = min(abs(u_min_v), abs(u_max_v))
    centre = np.asarray(path_feedback_rule(model) if gains is None else gains, dtype=float)
    if gains is None:
        centre = _within_ms_bounds(centre, model, [models[i] for i in corners], sample_time_s)
    # The rule's feedback at each level, best first; then (rule only) its neighbours at the last level.
    trials = [(centre, level) for level in levels]
    if gains is None:
        trials += [(centre * np.asarray(f), levels[-1]) for f in _NEIGHBOURS[1:]]
    tried: list[dict] = []
    best = None
    for fb, level in trials:
        ms_n = float(pid_ms(fb[None, :], [model], sample_time_s)[0])
        ms_c = float(max(pid_ms(fb[None, :], [models[i]], sample_time_s)[0] for i in corners)) if corners else ms_n
        if not (ms_n <= MS_MAX_NOMINAL and ms_c <= MS_MAX_CORNER):
            tried.append({"gains": fb.tolist(), "level": level, "ms": [ms_n, ms_c], "violation": None})
            continue
        reqs = requirements_for(models, ni, corners, level, sample_time_s, u_lim,
                                paper_overshoot_fraction=ROBUST_OVERSHOOT_TARGET)
        lp = prefilter_lp(tuple(float(v) for v in fb), models, reqs, horizon_s=LP_HORIZON_S,
                          sample_time_s=sample_time_s, thin_after_s=LP_THIN_AFTER_S, thin_every=LP_THIN_EVERY,
                          command_limit_v=COMMAND_FRACTION * u_lim, path_length_s=PATH_LENGTH_S)
        tried.append({"gains": fb.tolist(), "level": level, "ms": [ms_n, ms_c], "violation": lp.violation})
        if progress is not None:
            progress(f"path LP at R = {level:g}: Kp {fb[0]:.3g}, Ki {fb[1]:.3g} 1/s, Kd {fb[2]:.3g} s: "
                     f"ε* {lp.violation:+.4f}")
        if lp.taps is not None and (best is None or lp.violation < best[2].violation):
            best = (level, fb, lp, ms_n, ms_c)
        if lp.violation <= 0.0:
            break
    if best is None:
        raise ValueError("no feedback of the path design meets its sensitivity bounds or the command limit")
    level, fb, lp, ms_n, ms_c = best
    assert lp.taps is not None  # (best only holds solved LPs)
    controller = path_controller(tuple(float(v) for v in fb), lp.taps, model, sample_time_s, u_min_v, u_max_v)
    return PathDesign(controller, float(level), float(lp.violation), lp.binding, ms_n, ms_c, tuple(tried))


def _within_ms_bounds(gains: np.ndarray, model: FopdtModel, corners: Sequence[FopdtModel],
                      sample_time_s: float) -> np.ndarray:
    """The rule's gains scaled down (all three by one factor) until the sensitivity bounds hold.

    The rule comes from one plant (T/L ≈ 14); on a plant with a much smaller delay its gain
    grows as T/L and the corners' Ms with it, past the bound (a K +20 %, L +30 % corner of a
    T/L = 30 plant reaches Ms > 4 at the rule's gains)."""
    scales = np.geomspace(1.0, 0.05, 60)
    cands = scales[:, None] * gains[None, :]
    ok = pid_ms(cands, [model], sample_time_s) <= MS_MAX_NOMINAL
    for corner in corners:
        ok &= pid_ms(cands, [corner], sample_time_s) <= MS_MAX_CORNER
    return cands[int(np.argmax(ok))] if bool(np.any(ok)) else gains


def path_controller(gains: Sequence[float], taps: np.ndarray, model: FopdtModel, sample_time_s: float,
                    u_min_v: float, u_max_v: float) -> PathPidController:
    """The controller of feedback ``gains`` and path ``taps``, its governor predicting on ``model``.

    Parameters
    ----------
    gains : (Kp, Ki, Kd)
    taps : ndarray
        The path's impulse response (trailing zeros are dropped).
    model : FopdtModel
        The nominal model of the governor's prediction.
    sample_time_s, u_min_v, u_max_v : float

    Returns
    -------
    PathPidController
    """
    kp, ki, kd = (float(v) for v in gains)
    length = int(round(PATH_LENGTH_S / sample_time_s)) + 1
    path = np.asarray(taps, dtype=float)[:length]
    n = int(round(GOVERNOR_HORIZON_S / sample_time_s))
    padded = np.zeros(n)
    padded[: path.size] = path
    _, u_resp = path_response(padded, (kp, ki, kd), model, sample_time_s)
    ti = kp / ki if ki > 0.0 else math.inf
    return PathPidController(kp, ki, kd, TRACKING_TI / ti, tuple(float(v) for v in path),
                             tuple(float(v) for v in u_resp), min(abs(u_min_v), abs(u_max_v)), sample_time_s,
                             u_min_v, u_max_v)


def path_verification(controller: PathPidController, model: FopdtModel, models: Sequence[FopdtModel], env: Envelope,
                      u_min_v: float = -10.0, u_max_v: float = 10.0, paper_step_rpm: float = 200.0) -> dict:
    """What the design is recommended on: the envelope on the set's box corners (robust targets)
    and the paper step's worst settling ratio over ``models`` (the nominal envelope check is the
    controller file's ``envelope_check``, as for every envelope design).

    Parameters
    ----------
    controller : PathPidController
    model : FopdtModel
        The nominal model.
    models : sequence of FopdtModel
        The robust set.
    env : Envelope
    u_min_v, u_max_v : float
    paper_step_rpm : float

    Returns
    -------
    dict
        ``corners`` (the check's worst figures and ``ok``), ``worst_paper_ratio`` and ``ok``.
    """
    corner_models = [models[i] for i in box_corner_indices(models)]
    corners = check_envelope(controller, corner_models, env, targets=EnvelopeTargets.robust())
    ratios = []
    for m in models:
        step = simulate_steps(controller, m, [(0.0, paper_step_rpm)])[0]
        limit = held_input_limit_s(m, 0.0, paper_step_rpm, controller.sample_time_s, u_min_v, u_max_v)
        settling = step.settling_time_s
        ratios.append(settling / limit if settling is not None and limit else math.inf)
    worst = max(ratios)
    return {"corners": {**corners.worst(), "ok": corners.ok}, "worst_paper_ratio": worst,
            "ok": bool(corners.ok and math.isfinite(worst))}
