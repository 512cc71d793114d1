"""Saturation, the one definition every loop of the project uses (numpy only at import).

The neurons of the PIDNN saturate at ±1 and the actuator at [u_min, u_max]. Both are written
once here, against a small namespace of three functions (``fmin``, ``fmax``, ``sqrt``) so that
the same code runs on floats (the rig's per-sample paths), on numpy arrays (the simulator and
the batch of candidates the search judges) and on CasADi symbols (the NLP, whose module passes
``casadi.fmin``/``fmax``/``sqrt`` in; this module never imports casadi).

The hard saturation is ``min(max(x, lo), hi)``. A hard clip makes a closed-loop trajectory a
non-smooth function of the weights, so the NLP uses its smoothing

    sat_ε(x) = (sqrt((x + 1)² + ε) − sqrt((x − 1)² + ε)) / 2,

smooth for ε > 0 and equal to the hard sat(x) at ε = 0 (it differs from it by at most √ε/2);
a range [lo, hi] is mapped onto [−1, 1] around its middle. ``eps=None`` is the hard one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from servotune.kernel.contract import Symbolic


class Ops(NamedTuple):
    """The three elementwise functions the saturation needs, for one kind of number."""

    fmin: Callable
    fmax: Callable
    sqrt: Callable


NUMPY = Ops(np.minimum, np.maximum, np.sqrt)
FLOATS = Ops(min, max, math.sqrt)


def sat(x: Symbolic, eps: Symbolic = None, ops: Ops = NUMPY) -> Symbolic:
    """A neuron's saturation: clip to [−1, 1], or its smoothing of width ``eps``.

    Parameters
    ----------
    x : float, ndarray or CasADi symbol
        Net input of the neuron.
    eps : float or CasADi symbol, optional
        None for the hard saturation; otherwise the smoothing parameter ε ≥ 0 of the module
        docstring (ε = 0 gives the hard saturation's values).
    ops : Ops
        ``fmin``, ``fmax``, ``sqrt`` for the kind of ``x``: :data:`NUMPY` (default),
        :data:`FLOATS`, or CasADi's.

    Returns
    -------
    same kind as ``x``
        The saturated value, in [−1, 1].
    """
    if eps is None:
        if type(x) is float:  # the per-sample paths: numpy's ufuncs cost ten times more on a float
            return _float_clip(x, -1.0, 1.0)
        return ops.fmin(ops.fmax(x, -1.0), 1.0)
    return 0.5 * (ops.sqrt((x + 1.0) ** 2 + eps) - ops.sqrt((x - 1.0) ** 2 + eps))


def clip(x: Symbolic, lo: Symbolic, hi: Symbolic, eps: Symbolic = None, ops: Ops = NUMPY) -> Symbolic:
    """Saturation to [``lo``, ``hi``] (the actuator): :func:`sat` mapped onto the range.

    Parameters
    ----------
    x : float, ndarray or CasADi symbol
        The unsaturated value (e.g. the command [V]).
    lo, hi : float or CasADi symbol
        The range, lo < hi.
    eps : float or CasADi symbol, optional
        None for the hard clip min(max(x, lo), hi); otherwise ε of :func:`sat`, applied to
        x mapped onto [−1, 1].
    ops : Ops
        As for :func:`sat`.

    Returns
    -------
    same kind as ``x``
        The clipped value.
    """
    if eps is None:
        if type(x) is float and type(lo) is float and type(hi) is float:  # as in sat
            return _float_clip(x, lo, hi)
        return ops.fmin(ops.fmax(x, lo), hi)
    mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    return mid + half * sat((x - mid) / half, eps, ops)


def _float_clip(x: float, lo: float, hi: float) -> float:
    # np.minimum(np.maximum(x, lo), hi) on plain floats, bit for bit: numpy passes a NaN through
    # and, of two equal values (−0.0 and 0.0), returns the second; min/max return the first.
    if x != x:
        return x
    return min(hi, max(lo, x))
