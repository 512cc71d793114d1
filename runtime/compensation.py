"""Dead-band and offset compensation: an inverse dead zone with a smooth zone near zero (numpy only).

The static curve of a DC servo (``servotune.sysid.static_curve``) is y = K·(u − u₊) forward and
K·(u − u₋) backward, with a dead band between. A controller that commands v as if the plant were
linear (y = K·v) gets it back when the command sent is

    u = v − offset + dead_band·tanh(v / smooth),

offset = −(u₊ + u₋)/2 and dead_band = (u₊ − u₋)/2: for |v| ≫ smooth this is v + u₊ or v + u₋, the
inverse of the dead zone. The tanh makes the switch between the branches smooth over ±smooth
volts, so that sensor noise around zero speed does not chatter the command between ±dead_band (the
CE110 manual's anti-dead-zone experiment shows that chatter with a hard switch). ``fraction`` < 1
compensates only part of the band (a margin against over-compensating a band that shrinks warm).

:class:`CompensatedController` wraps any controller on the step contract: the inner controller
computes v (its own clamp and anti-windup act on v), the compensation maps it to u, and u is
clipped to the range. It is stored in the controller file as the object ``compensation`` and
applied by ``servotune run`` and ``servotune simulate`` (:func:`compensated_from_file`). That
object may also hold ``ripple`` (:mod:`servotune.runtime.ripple_canceller`: the tacho's commutator
ripple cancelled on the measurement), with or without the dead-band keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from servotune.kernel.contract import FloatOrArray, InnerRange, RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import object_with_keys
from servotune.runtime.ripple_canceller import RippleCancelledController, RippleCanceller


class StaticCurveLike(Protocol):
    """What the compensation reads of a fitted static curve (``servotune.sysid.static_curve.StaticCurve``;
    the runtime does not import sysid)."""

    @property
    def dead_band_v(self) -> float | None: ...

    @property
    def offset_v(self) -> float | None: ...

COMPENSATION_KEYS = ("offset_v", "dead_band_v", "smooth_v", "fraction")


@dataclass(frozen=True)
class DeadBandCompensation:
    """u = v − offset_v + fraction·dead_band_v·tanh(v/smooth_v).

    Parameters
    ----------
    offset_v : float
        The command offset of the static curve [V] (−(u₊ + u₋)/2).
    dead_band_v : float
        Half-width of the dead band [V], >= 0.
    smooth_v : float
        Width of the smooth zone near zero [V], > 0.
    fraction : float
        Share of the band compensated, in [0, 1].
    """

    offset_v: float
    dead_band_v: float
    smooth_v: float = 0.05
    fraction: float = 1.0

    def __post_init__(self) -> None:
        for name in COMPENSATION_KEYS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"compensation {name} must be a finite number, got {value!r}")
        if self.dead_band_v < 0.0 or self.dead_band_v > 5.0:
            raise ValueError(f"compensation dead_band_v must be in [0, 5] V, got {self.dead_band_v}")
        if abs(self.offset_v) > 5.0:
            raise ValueError(f"compensation offset_v must be within ±5 V, got {self.offset_v}")
        if not 1e-4 <= self.smooth_v <= 5.0:
            raise ValueError(f"compensation smooth_v must be in [1e-4, 5] V, got {self.smooth_v}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"compensation fraction must be in [0, 1], got {self.fraction}")

    @classmethod
    def from_static_curve(cls, curve: StaticCurveLike, smooth_v: float = 0.05,
                          fraction: float = 1.0) -> DeadBandCompensation:
        """The compensation of a fitted static curve (``servotune.sysid.static_curve.StaticCurve``).

        Parameters
        ----------
        curve : StaticCurve
            With both branches measured (``dead_band_v`` and ``offset_v`` not None).
        smooth_v : float
            Smooth zone [V].
        fraction : float
            Share of the band to compensate.

        Returns
        -------
        DeadBandCompensation
        """
        if curve.dead_band_v is None or curve.offset_v is None:
            raise ValueError("the static curve has only one branch: its dead band and offset are not known")
        return cls(float(curve.offset_v), max(float(curve.dead_band_v), 0.0), smooth_v, fraction)

    def command_v(self, v_v: float) -> float:
        """The command u [V] that gives the linear plant's response to ``v_v``.

        Parameters
        ----------
        v_v : float
            The controller's output [V].

        Returns
        -------
        float
        """
        return v_v - self.offset_v + self.fraction * self.dead_band_v * math.tanh(v_v / self.smooth_v)

    def virtual_v(self, u_v: float) -> float:
        """The inverse of :meth:`command_v` (it is strictly increasing): v for a command u [V].

        Parameters
        ----------
        u_v : float

        Returns
        -------
        float
        """
        lo, hi = u_v + self.offset_v - self.dead_band_v - 1.0, u_v + self.offset_v + self.dead_band_v + 1.0
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.command_v(mid) < u_v else (lo, mid)
        return 0.5 * (lo + hi)

    def to_dict(self) -> dict:
        """The ``compensation`` object of a controller file."""
        return {"offset_v": self.offset_v, "dead_band_v": self.dead_band_v, "smooth_v": self.smooth_v,
                "fraction": self.fraction}

    @classmethod
    def from_dict(cls, data: object, where: str = "controller") -> DeadBandCompensation:
        """Read a ``compensation`` object (``InputError`` naming ``where`` when invalid).

        Parameters
        ----------
        data : object
            The JSON value.
        where : str
            The file named in errors.

        Returns
        -------
        DeadBandCompensation
        """
        data = object_with_keys(data, ("offset_v", "dead_band_v"), COMPENSATION_KEYS, "'compensation'", where)
        try:
            return cls(**{k: data[k] for k in COMPENSATION_KEYS if k in data})
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class CompensatedController(InnerRange):
    """A controller on the step contract whose output passes the dead-band compensation.

    Parameters
    ----------
    inner : controller
        Any controller with ``initial_state``, ``step``, ``sample_time_s``, ``u_min_v``, ``u_max_v``.
    compensation : DeadBandCompensation
    """

    inner: RangedController
    compensation: DeadBandCompensation

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> object:
        """The inner controller's state, started bumplessly at the v that gives the command ``u``."""
        return self.inner.initial_state(r, y, self.compensation.virtual_v(float(u)) if u else 0.0)

    def step(self, state: object, r: FloatOrArray, y: FloatOrArray) -> tuple[float, object]:
        """v from the inner controller, then u = command_v(v) clipped to the range."""
        v, state = self.inner.step(state, r, y)
        u = self.compensation.command_v(float(v))
        return min(max(u, self.inner.u_min_v), self.inner.u_max_v), state


def compensated_from_file(controller: RangedController, data: dict, where: str = "controller") -> RangedController:
    """``controller`` wrapped in the compensation the file's ``compensation`` object names, if any.

    Parameters
    ----------
    controller : controller
        The file's controller.
    data : dict
        The controller file's object.
    where : str
        The file named in errors.

    Returns
    -------
    controller
        ``controller`` itself when the file has no ``compensation``; with a ``ripple`` object,
        wrapped first in its :class:`~servotune.runtime.ripple_canceller.RippleCancelledController`.
    """
    comp = data.get("compensation")
    if comp is None:
        return controller
    if isinstance(comp, dict) and "ripple" in comp:
        # The ripple is cancelled on the measurement, inside the dead-band compensation: the
        # canceller's model then sees the linearised command v (servotune.runtime.ripple_canceller).
        controller = RippleCancelledController(controller, RippleCanceller.from_dict(comp["ripple"], where))
        comp = {k: v for k, v in comp.items() if k != "ripple"}
        if not comp:
            return controller
    return CompensatedController(controller, DeadBandCompensation.from_dict(comp, where))
