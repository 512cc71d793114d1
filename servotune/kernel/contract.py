"""The one step contract every controller follows, in the simulator and on the rig.

A controller is an immutable object with two methods:

``initial_state(r, y, u)``
    The state from which the first ``step(state, r, y)`` returns ``u`` (bumpless start from an
    operating point; ``u = 0`` for a start from rest).
``step(state, r, y) -> (u, state)``
    One sample: set-point ``r`` and measurement ``y`` [tacho V] in, actuator command ``u`` [V]
    out, with the next state returned rather than stored. No clock is read: the controller
    knows its sample time from its parameters.

``r``, ``y`` and the state may be floats or numpy arrays of one shape (many plants at once, for
Monte-Carlo); the rules are elementwise. States are NamedTuples: cheap to build, immutable.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeAlias, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

FloatOrArray: TypeAlias = float | npt.NDArray[np.float64]
"""A signal of the step contract: a float (one plant; the rig's per-sample path) or a numpy array
of one shape (many plants or candidates at once, elementwise)."""

Symbolic: TypeAlias = Any
"""A value of the control-law parts written once for floats, numpy arrays and CasADi symbols (the
saturations, the PID law, the PIDNN's forward pass; the NLP passes CasADi's ``SX`` through them).
``Any``: the kernel never imports casadi, so its symbol types cannot be named here, and
:data:`FloatOrArray` would reject them."""

State = TypeVar("State")


@runtime_checkable
class Controller(Protocol[State]):
    """Anything with ``initial_state`` and ``step`` as described in this module.

    ``State`` is the controller's own state type (a NamedTuple: :class:`~servotune.kernel.pid.PidState`,
    :class:`~servotune.kernel.pidnn.PidnnState`, ...); a bare ``Controller`` accepts any.
    """

    @property
    def sample_time_s(self) -> float: ...  # read-only, so that frozen dataclasses follow the protocol

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> State:
        """The state from which the first ``step`` returns ``u``: a bumpless start.

        Parameters
        ----------
        r : float or ndarray
            Set-point at the start [V].
        y : float or ndarray
            Measurement at the start [tacho V].
        u : float or ndarray
            Actuator command the first step returns [V]; 0 for a start from rest.

        Returns
        -------
        state
            The controller's state (a NamedTuple of floats or arrays).
        """
        ...

    def step(self, state: State, r: FloatOrArray, y: FloatOrArray) -> tuple[FloatOrArray, State]:
        """One sample of the control law.

        Parameters
        ----------
        state
            The state returned by ``initial_state`` or the previous ``step``.
        r : float or ndarray
            Set-point [V].
        y : float or ndarray
            Measurement [tacho V].

        Returns
        -------
        u : float or ndarray
            Actuator command [V].
        state
            The next state.
        """
        ...


@runtime_checkable
class RangedController(Controller[State], Protocol[State]):
    """A controller that also states its actuator range, as every kind of a controller file does."""

    @property
    def u_min_v(self) -> float: ...  # lowest command [V]

    @property
    def u_max_v(self) -> float: ...  # highest command [V]


class InnerRange:
    """For a wrapper of an ``inner`` controller (a compensation, a canceller): its sample time and
    actuator range are the inner controller's."""

    inner: RangedController

    @property
    def sample_time_s(self) -> float:
        """Ts [s] of the inner controller."""
        return self.inner.sample_time_s

    @property
    def u_min_v(self) -> float:
        """The inner controller's lowest command [V]."""
        return self.inner.u_min_v

    @property
    def u_max_v(self) -> float:
        """The inner controller's highest command [V]."""
        return self.inner.u_max_v
