"""The guard rails every PIDNN learning rule shares: its settings, the fall-back check, the wrapper's face.

Shu's rule (``servotune.runtime.controllers.LearningPidnn``) and the model-based rule
(``servotune.runtime.learning.ModelLearningPidnn``) both read :class:`LearningSettings` and call
:func:`fall_back_check`; both show the loop the :class:`LearningWrapper`'s properties. Kept in a
module of their own so that ``controllers`` (which builds either rule, :func:`with_learning`) and
``learning`` import it, and not each other: no import cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from servotune.kernel.pidnn import PidnnController

__all__ = ["LEARNING_RULES", "MODEL_STEP_RULES", "LearningSettings", "LearningWrapper", "fall_back_check"]

LEARNING_RULES = ("shu", "model")
# The model-based rule's steps (servotune.runtime.learning.STEP_RULES).
MODEL_STEP_RULES = ("nlms", "gauss-newton")


@dataclass(frozen=True)
class LearningSettings:
    """How a PIDNN learns online, and the guard rails around it.

    Parameters
    ----------
    rate : float
        Gradient step of Shu's rule (normalised units).
    batch_samples : int
        m: the weights are updated once every m learning samples with the mean gradient of
        J = (1/m)·Σ e² over them (``servotune.kernel.pidnn.shu_update`` on the batch).
    bound_fraction : float
        Every weight stays inside w0 ± bound_fraction·max(|w0|, bound_floor) of its initial value
        (a box, so a sign never flips and the loop stays near the designed one).
    bound_floor : float
        Smallest half-width of the box, so that a zero initial weight may still move a little.
    error_band_v : float
        Learning pauses while |r − y| < error_band_v [tacho V]: around the set-point the error is
        mostly sensor noise, and learning from it only makes the weights drift.
    loss_window_samples : int
        Length of the window of the loss used by the fall-back.
    loss_limit_v2 : float
        Absolute fall-back limit on the windowed mean of (r − y)² [V²].
    loss_growth : float or None
        Relative fall-back limit: the windowed loss may not exceed loss_growth times the largest
        windowed loss of the first ``baseline_samples`` samples (the designed weights have barely
        moved then, so that is what the frozen network achieves on this plant). None disables it.
        It assumes the first seconds of the run excite the loop as much as later ones (true of
        the paper's scenarios and of repeated steps); if not, it falls back early, which is safe.
    baseline_samples : int
        Length of that baseline period (>= loss_window_samples).

    Once the learned weights have moved and either limit is exceeded, the initial weights are
    restored, learning stays off for the rest of the run and an event is logged.
    tie_integral_weights : bool
        Keep the I neuron's weights opposite (w_r = −w_y) by projecting its update on (1, −1).
        The I neuron integrates w_r·r + w_y·y, which vanishes at y = r only if w_r = −w_y: left
        free, Shu's rule breaks the symmetry and leaves a steady-state error (10 RPM on the
        paper's plant in the load scenario). False gives Shu's rule exactly.
    rule : {"shu", "model"}
        Which learning rule :func:`with_learning` builds: Shu's sign-Jacobian rule
        (:class:`LearningPidnn`) or the gradient through the identified plant model
        (:class:`servotune.runtime.learning.ModelLearningPidnn`, which needs the model).
    model_step_rule : {"nlms", "gauss-newton"}
        The model-based rule's step (``ModelLearningPidnn.step_rule``): a normalised step per
        batch, or a Gauss–Newton step per set-point change (then ``rate`` is its fraction, 1
        for the full step). Ignored by Shu's rule.
    """

    rate: float = 0.02
    batch_samples: int = 10
    bound_fraction: float = 0.5
    bound_floor: float = 1e-3
    error_band_v: float = 0.02
    loss_window_samples: int = 100
    loss_limit_v2: float = 0.25
    loss_growth: float | None = 1.25
    baseline_samples: int = 300
    tie_integral_weights: bool = True
    rule: str = "shu"
    model_step_rule: str = "nlms"

    def __post_init__(self) -> None:
        if self.rule not in LEARNING_RULES:
            raise ValueError(f"rule must be one of {LEARNING_RULES}, got {self.rule!r}")
        if self.model_step_rule not in MODEL_STEP_RULES:
            raise ValueError(f"model_step_rule must be one of {MODEL_STEP_RULES}, got {self.model_step_rule!r}")
        for name in ("rate", "bound_fraction", "bound_floor", "error_band_v", "loss_limit_v2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("batch_samples", "loss_window_samples", "baseline_samples"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.baseline_samples < self.loss_window_samples:
            raise ValueError("baseline_samples must be >= loss_window_samples")
        if self.loss_growth is not None and not (math.isfinite(self.loss_growth) and self.loss_growth >= 1.0):
            raise ValueError(f"loss_growth must be >= 1 or None, got {self.loss_growth!r}")


def fall_back_check(s: LearningSettings, k: int, baseline: float, losses) -> tuple[float, str | None]:
    """The guard rail shared by every learning rule, on a full window of squared errors.

    Returns the baseline (the largest windowed loss of the first ``baseline_samples`` samples)
    and, when the windowed loss exceeds its limit, the event text of a fall-back (else None).
    """
    loss = sum(losses) / s.loss_window_samples
    if k <= s.baseline_samples:
        baseline = max(baseline, loss)
    limit = s.loss_limit_v2
    if s.loss_growth is not None and k > s.baseline_samples and baseline > 0.0:
        limit = min(limit, s.loss_growth * baseline)
    if loss > limit:
        return baseline, (f"learning fall-back: windowed loss {loss:.4g} V^2 > limit {limit:.4g} V^2; "
                          "initial weights restored, learning off")
    return baseline, None


_W = TypeVar("_W", tuple[float, ...], np.ndarray)  # how a rule holds its weights


class LearningWrapper(Generic[_W]):
    """What every learning PIDNN shows the loop and the safety clamp, whatever its rule.

    A subclass holds ``network`` (the PIDNN it wraps) and sets ``_w0``, ``_lower`` and ``_upper``
    (initial weights and the weight box) in ``__post_init__``.
    """

    # Declared for static tools; the subclasses (frozen dataclasses) set them (Shu's rule as
    # tuples of floats, the model-based rule as arrays).
    network: PidnnController
    _w0: _W
    _lower: _W
    _upper: _W

    @property
    def sample_time_s(self) -> float:
        return self.network.sample_time_s

    @property
    def u_min_v(self) -> float:
        return self.network.u_min_v

    @property
    def u_max_v(self) -> float:
        return self.network.u_max_v

    @property
    def initial_weights(self) -> np.ndarray:
        return np.array(self._w0)  # a copy: the caller may change it

    @property
    def weight_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the weight box, layout of ``PidnnController.weights``."""
        return np.array(self._lower), np.array(self._upper)
