"""The sampled loop's own limit: the earliest sample at which *any* zero-order-hold input settles a step.

:mod:`servotune.design.bounds` gives T*, the limit for a continuous input, and the first sample at or after
it. A controller at Ts can change its output only at sample instants, so its true limit can be a
sample later; and when the limit is only a few samples, "ratio ≤ 1.3" can leave no slack at all
(1.3 × 3 samples still means sample 3). This module finds, by linear programming (scipy, imported
here only), the smallest k for which some input sequence within [u_min, u_max] keeps every sampled
output from instant k on inside the band: an open-loop, fully informed controller that knows the
plant and the step in advance, so no feedback controller can settle earlier.

The output at the sample instants is affine in the inputs (:mod:`servotune.kernel.plant`'s exact
discretisation, fractional delay included, stepped by its one recursion). The horizon runs
d + 2 + ``tail`` samples past k; the last d + 2 inputs are fixed at the hold input y1/K and the
output must also be inside the band at the end: from there the plant settles monotonically to y1
under a constant input, so it never leaves the band afterwards, and the answer is exact, not a truncation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from servotune.design.bounds import setpoint_step_bound_s
from servotune.kernel.model import FopdtModel
from servotune.kernel.plant import discretise, simulate


@dataclass(frozen=True)
class ZohLimit:
    """Earliest settling sample of any held input, and one input sequence that achieves it."""

    samples: int
    time_s: float
    inputs_v: tuple  # u[0], u[1], … from the step instant; the hold input after the last one


def _affine_outputs(model: FopdtModel, sample_time_s: float, from_v: float, n: int):
    """(A, c) with y[j] = A[j] @ u + c[j], j = 0..n, for inputs u[0..n−1] from rest at from_v.

    Both come from the plant's own recursion (:func:`servotune.kernel.plant.simulate`): ``c`` is
    the response to the rest input held, and A is Toeplitz in the response to a unit pulse
    (the plant is linear and time-invariant).
    """
    p = discretise(model, sample_time_s)
    pulse = np.zeros(n + 1)
    pulse[0] = 1.0
    h = simulate(p, pulse)
    k, j = np.indices((n + 1, n))
    a_mat = np.where(k >= j, h[np.maximum(k - j, 0)], 0.0)
    c = simulate(p, np.zeros(n + 1), u0_v=from_v / model.gain, gain=model.gain)
    return a_mat, c


def _inputs_settling_at(model, from_v, to_v, band_v, sample_time_s, u_min_v, u_max_v, k, tail):
    """An input sequence whose output is in the band from sample k on, or None if there is none."""
    from scipy.optimize import linprog  # scipy only for this analysis

    # The last inputs the output still remembers (the plant's history) are fixed at the hold input.
    n_fixed = discretise(model, sample_time_s).buffer_length
    n = k + n_fixed + tail
    a_mat, c = _affine_outputs(model, sample_time_s, from_v, n)
    rows = np.arange(k, n + 1)
    a_ub = np.vstack([a_mat[rows], -a_mat[rows]])
    b_ub = np.concatenate([to_v + band_v - c[rows], -(to_v - band_v) + c[rows]])
    hold = to_v / model.gain
    bounds = [(u_min_v, u_max_v)] * (n - n_fixed) + [(hold, hold)] * n_fixed
    res = linprog(np.zeros(n), A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    return res.x[: n - n_fixed] if res.status == 0 else None


def zoh_settling_limit(model: FopdtModel, from_v: float, to_v: float, band_v: float, sample_time_s: float,
                       u_min_v: float = -10.0, u_max_v: float = 10.0, max_samples: int = 2000,
                       tail: int = 20) -> ZohLimit:
    """The earliest sample k at which some held input in [u_min, u_max] has y inside
    ``to_v ± band_v`` from k on, starting from rest at ``from_v`` with the step at sample 0.

    Parameters
    ----------
    model : FopdtModel
        The plant.
    from_v, to_v : float
        The output at rest before the step and the new set-point [V].
    band_v : float
        Half-width of the settling band around ``to_v`` [V].
    sample_time_s : float
        Ts [s] of the held input.
    u_min_v, u_max_v : float
        Input range [V].
    max_samples : int
        The search gives up beyond this many samples.
    tail : int
        Extra samples the horizon runs past d + 2 (see the module doc).

    Returns
    -------
    ZohLimit
        The earliest sample, its time and one input sequence that settles there.

    Raises
    ------
    ValueError
        If the hold input is outside the range or nothing settles by ``max_samples``.
    """
    hold = to_v / model.gain
    if not (u_min_v <= hold <= u_max_v) or not band_v > 0.0 or not sample_time_s > 0.0:
        raise ValueError("the new set-point cannot be held with this input range, or band/Ts <= 0")
    if abs(to_v - from_v) <= band_v:
        return ZohLimit(0, 0.0, ())
    # Settling is monotone in k (a sequence that settles by k also settles by k + 1): start at the
    # continuous held-input bound, which the sampled limit lies within a sample or two of, and walk
    # to the earliest feasible k (2–3 LPs instead of a bisection's 8–9; the same k).
    def settles(k: int):
        return _inputs_settling_at(model, from_v, to_v, band_v, sample_time_s, u_min_v, u_max_v, k, tail)

    try:
        guess = int(math.floor(setpoint_step_bound_s(model, from_v, to_v, band_v, u_min_v, u_max_v)
                               / sample_time_s))
    except ValueError:
        guess = 1
    k = min(max(1, guess), max_samples)
    u = settles(k)
    if u is not None:
        while k > 1 and (earlier := settles(k - 1)) is not None:
            k, u = k - 1, earlier
        return ZohLimit(k, k * sample_time_s, tuple(float(x) for x in u))
    lo, hi = k, k + 1
    while (u := settles(hi)) is None:
        lo, hi = hi, hi + 2 * (hi - lo)
        if hi > max_samples:
            raise ValueError(f"no held input settles by {max_samples} samples")
    while hi - lo > 1:
        mid = (lo + hi) // 2
        ok = settles(mid)
        lo, hi, u = (lo, mid, ok) if ok is not None else (mid, hi, u)
    return ZohLimit(hi, hi * sample_time_s, tuple(float(x) for x in u))


def ratio_target_samples(limit_samples: int, ratio: float) -> int:
    """The last sample a ``ratio`` target allows for a limit of ``limit_samples`` (floor, as the
    metrics compare settling times at sample instants)."""
    return int(math.floor(ratio * limit_samples + 1e-9))
