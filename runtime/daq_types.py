"""The parts of ``nidaqmx`` the DAQ backend uses, as Protocols (numpy-free, nidaqmx-free).

``nidaqmx`` is an optional dependency and ships no type information, so
:mod:`servotune.runtime.daq_backend` types what it holds by these: the methods and attributes it
calls, and nothing more. The driver's objects (``nidaqmx.Task``, ``nidaqmx.system.WatchdogTask``,
the stream readers and writers) follow them, and so do the tests' fake card.
"""

from __future__ import annotations

from typing import Protocol

__all__ = ["AiChannels", "AnalogReader", "AnalogWriter", "AoChannels", "DaqTask", "DoChannels", "InStream",
           "LineWriter", "Timing", "Watchdog"]


class AoChannels(Protocol):
    """``task.ao_channels``."""

    def add_ao_voltage_chan(self, physical_channel: str, *, min_val: float, max_val: float) -> object: ...


class AiChannels(Protocol):
    """``task.ai_channels``."""

    def add_ai_voltage_chan(self, physical_channel: str, *, terminal_config: object, min_val: float,
                            max_val: float) -> object: ...


class DoChannels(Protocol):
    """``task.do_channels``."""

    def add_do_chan(self, lines: str) -> object: ...


class Timing(Protocol):
    """``task.timing``."""

    def cfg_samp_clk_timing(self, rate: float, *, sample_mode: object) -> None: ...


class InStream(Protocol):
    """``task.in_stream``: the card's count of the samples acquired."""

    @property
    def total_samp_per_chan_acquired(self) -> int: ...


class DaqTask(Protocol):
    """A ``nidaqmx.Task`` with one kind of channel (AO, AI or a DO line)."""

    @property
    def ao_channels(self) -> AoChannels: ...

    @property
    def ai_channels(self) -> AiChannels: ...

    @property
    def do_channels(self) -> DoChannels: ...

    @property
    def timing(self) -> Timing: ...

    @property
    def in_stream(self) -> InStream: ...

    @property
    def out_stream(self) -> object: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class Watchdog(Protocol):
    """A ``nidaqmx.system.WatchdogTask`` (the parts a run uses once it is armed)."""

    @property
    def expired(self) -> bool: ...

    def reset_timer(self) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class AnalogReader(Protocol):
    """An ``AnalogSingleChannelReader``."""

    def read_one_sample(self, timeout: float = ...) -> float: ...


class AnalogWriter(Protocol):
    """An ``AnalogSingleChannelWriter``."""

    def write_one_sample(self, data: float, timeout: float = ...) -> None: ...


class LineWriter(Protocol):
    """A ``DigitalSingleChannelWriter`` on the drive-enable line."""

    def write_one_sample_one_line(self, data: bool, timeout: float = ...) -> None: ...
