"""The second process the pipeline designs its robust PID in: result, progress, errors, and its end."""

from __future__ import annotations

import os
import time

import pytest

from servotune.side_process import SideProcess, cores_available


def square_with_progress(x: float, progress=None) -> float:
    progress(f"squaring {x}")
    progress("done")
    return x * x


def fail_with_progress(progress=None) -> None:
    progress("about to fail")
    raise ValueError("bad model")


def pid_and_sleep(seconds: float, progress=None) -> int:
    progress(str(os.getpid()))
    time.sleep(seconds)
    return os.getpid()


def test_the_result_and_the_progress_lines_come_back():
    with SideProcess(square_with_progress, 3.0) as side:
        value, lines = side.result()
    assert value == 9.0
    assert lines == ["squaring 3.0", "done"]


def test_an_error_in_the_child_is_raised_in_the_caller():
    with SideProcess(fail_with_progress) as side, pytest.raises(ValueError, match="bad model"):
        side.result()


def test_it_runs_in_another_process():
    with SideProcess(pid_and_sleep, 0.0) as side:
        child_pid, _ = side.result()
    assert child_pid != os.getpid()


def test_leaving_the_block_early_ends_the_child():
    side = SideProcess(pid_and_sleep, 60.0)
    with pytest.raises(KeyboardInterrupt), side:
        raise KeyboardInterrupt  # the caller is interrupted while the child still designs
    assert not side._process.is_alive()
    assert side._process.exitcode is not None and side._process.exitcode != 0


def test_cores_available_counts_at_least_one():
    assert cores_available() >= 1
