"""The pacing strategies on their own: which instant each sample belongs to, and what a stall skips."""

import math

import pytest

from servotune.runtime.pacing import FreeRunning, Sample, SampleClock, SoftwareClock, make_pacer
from tests.runtime.fake_daqmx import VirtualClock

TS = 0.01


class Reader:
    """Reads 1.0, 2.0, … ; ``stall_at`` the read that takes ``stall_s`` of the clock first."""

    def __init__(self, clock=None, stall_at=None, stall_s=0.0):
        self.clock, self.stall_at, self.stall_s = clock, stall_at, stall_s
        self.reads = 0
        self.held: list[int] = []

    def read_y(self):
        self.reads += 1
        if self.reads == self.stall_at:
            self.clock.sleep(self.stall_s)
        return float(self.reads)

    def hold(self, n):
        self.held.append(n)


def test_free_running_serves_each_instant_in_turn():
    clock = VirtualClock()
    pacer = FreeRunning(Reader(), clock)
    samples = [pacer.next_sample(k) for k in range(3)]
    assert [(s.k, s.y, s.missed, s.lateness_s) for s in samples] == [(k, k + 1.0, 0, 0.0) for k in range(3)]
    assert pacer.t0_s == samples[0].start_s


def test_software_pacing_waits_for_each_deadline():
    clock = VirtualClock()
    pacer = SoftwareClock(Reader(clock), clock, TS, 0.25 * TS, 0.001, 10)
    first = pacer.next_sample(0)
    second = pacer.next_sample(1)
    assert (first.k, second.k) == (0, 1) and second.missed == 0
    assert second.start_s - pacer.t0_s == pytest.approx(TS, abs=0.25 * TS)
    assert 0.0 <= second.lateness_s <= 0.25 * TS


def test_a_stall_skips_the_instants_that_went_by_and_the_plant_lives_through_them():
    clock = VirtualClock()
    reader = Reader(clock)
    pacer = SoftwareClock(reader, clock, TS, 0.25 * TS, 0.001, 100)
    pacer.next_sample(0)
    clock.sleep(0.055)  # a freeze of 5.5 samples after the first cycle
    late = pacer.next_sample(1)
    assert late.k == 6 and late.missed == 5 and reader.held == [5]
    assert late.start_s - pacer.t0_s == pytest.approx(6 * TS, abs=0.25 * TS)


def test_an_instant_past_the_end_is_no_sample_to_step_on():
    clock = VirtualClock()
    pacer = SoftwareClock(Reader(clock), clock, TS, 0.25 * TS, 0.001, 3)
    pacer.next_sample(0)
    clock.sleep(1.0)
    end = pacer.next_sample(1)
    assert end.past_end and end.k >= 3 and math.isnan(end.y)


class Card:
    """A hardware-timed backend whose sample index follows a script."""

    hardware_timed = True

    def __init__(self, indices):
        self.indices = list(indices)
        self.sample_index, self.staleness_s, self.t_read_s = -1, 0.0, math.nan

    def read_y(self):
        self.sample_index = self.indices.pop(0)
        self.t_read_s = 5.0 + self.sample_index * TS + 0.001
        self.staleness_s = 0.001
        return 0.5


def test_the_card_count_names_the_instant_and_the_skipped_ones():
    pacer = SampleClock(Card([0, 1, 4]), TS, 10)
    assert [pacer.next_sample(0).k, pacer.next_sample(1).k] == [0, 1]
    third = pacer.next_sample(2)
    assert third.k == 4 and third.missed == 2 and third.lateness_s == 0.001
    assert pacer.t0_s == pytest.approx(5.001)


def test_a_card_count_that_goes_back_is_a_backend_bug():
    pacer = SampleClock(Card([0, 3, 2]), TS, 10)
    pacer.next_sample(0)
    pacer.next_sample(1)
    with pytest.raises(RuntimeError, match="went back from 4 to 2"):
        pacer.next_sample(4)


def test_the_strategy_follows_the_backend_and_the_settings():
    clock = VirtualClock()
    assert make_pacer(Card([]), True, clock, TS, 0.0025, 0.001, 5).name == "hardware"
    assert make_pacer(Card([]), False, clock, TS, 0.0025, 0.001, 5).name == "none"
    assert make_pacer(Reader(), True, clock, TS, 0.0025, 0.001, 5).name == "software"


def test_a_sample_refuses_a_negative_instant():
    with pytest.raises(ValueError, match="k >= 0"):
        Sample(-1, 0.0, 0.0, 0.0, 0)
