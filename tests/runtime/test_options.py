"""RigOptions: the CE110's limits exactly as before, other rigs' limits in their own units, the card's refusals."""

import math

import pytest

from servotune.kernel.rig import CE110, Rig
from servotune.runtime.options import RigOptions, ScaledSensor
from servotune.runtime.safety import SafetyGuard, SafetyLimits

DRIVE_RPM = Rig(name="lab-drive", u_min=0.0, u_max=24.0, y_unit="rpm", y_quantity="speed", rpm_per_y=1.0,
                y_min=None, y_max=None, step_y=200.0)
HEATER = Rig(name="tclab", u_min=0.0, u_max=100.0, u_unit="%", y_unit="degC", y_quantity="temperature",
             rpm_per_y=None, y_min=None, y_max=None, step_y=5.0)


def test_the_ce110_limits_are_the_defaults_exactly():
    assert RigOptions().safety_limits() == SafetyLimits()
    assert RigOptions().safety_limits(daq=True) == SafetyLimits()
    assert RigOptions(u_limit=3.0).clamp() == (-3.0, 3.0)


def test_a_drive_in_rpm_is_clamped_to_its_range_and_checked_in_rpm():
    limits = RigOptions(DRIVE_RPM).safety_limits()
    assert (limits.u_min_v, limits.u_max_v) == (0.0, 24.0)
    assert (limits.y_min_v, limits.y_max_v) == (-math.inf, math.inf)  # no ±10 V converter limit
    # the noise band's floor and cap are the CE110's tacho volts times the design step (200 rpm)
    assert limits.noise_band_floor_v == pytest.approx(1.0) and limits.noise_band_cap_v == pytest.approx(50.0)
    assert limits.response_du_v == pytest.approx(0.5 * 24.0 / 20.0)
    guard = SafetyGuard(limits, 0.01)
    assert guard.sensor_fault(2500.0) is None  # a 2500 rpm motor is no sensor fault
    assert "nan" in guard.sensor_fault(math.nan)
    assert RigOptions(DRIVE_RPM, u_limit=12.0).clamp() == (0.0, 12.0)


def test_a_known_sensor_range_is_checked_in_its_unit():
    rig = Rig(name="t", u_min=0.0, u_max=100.0, u_unit="%", y_unit="degC", y_quantity="temperature", rpm_per_y=None,
              y_min=-10.0, y_max=150.0, step_y=5.0)
    guard = SafetyGuard(RigOptions(rig).safety_limits(), 0.1)
    assert guard.sensor_fault(149.0) is None
    assert guard.sensor_fault(151.0) == "sensor fault: reading 151 degC outside [-10, 150] degC"


def test_a_clamp_without_zero_is_refused():
    with pytest.raises(ValueError, match="leaves no range around 0"):
        RigOptions(Rig(name="x", u_min=2.0, u_max=24.0, y_unit="rpm", y_quantity="speed", rpm_per_y=1.0,
                       y_min=None, y_max=None))


def test_the_card_writes_volts_one_to_one_and_refuses_a_drive_it_cannot_give():
    with pytest.raises(ValueError, match="±10 V at most"):
        RigOptions(DRIVE_RPM).daq_config(0.01)
    with pytest.raises(ValueError, match="is written to the card's AO as volts"):
        RigOptions(HEATER).daq_config(0.01)
    # narrowed into the card's range, the drive's sensor still needs its scale to the ADC's volts
    with pytest.raises(ValueError, match="per_adc_volt"):
        RigOptions(DRIVE_RPM, u_limit=10.0).daq_config(0.01)
    scaled = Rig(name="d", u_min=0.0, u_max=10.0, y_unit="rpm", y_quantity="speed", rpm_per_y=1.0,
                 y_per_adc_volt=300.0, y_min=None, y_max=None, step_y=200.0)
    config = RigOptions(scaled).daq_config(0.01)
    assert (config.ao_min_v, config.ao_max_v) == (-10.0, 10.0) and config.watchdog_s == 0.25
    assert RigOptions(scaled).sensor_range(daq=True) == (-3000.0, 3000.0)  # the AI range, in rpm
    assert RigOptions().daq_config(0.5).watchdog_s == 1.0  # two samples at a long Ts
    assert RigOptions(max_late=0).daq_config(0.01).max_stale_reads == 25


def test_a_scaled_sensor_reads_in_its_unit_and_is_the_card_otherwise():
    class Card:
        name = "daq"
        hardware_timed = True
        sample_index = 7

        def read_y(self):
            return 2.5

        def write_u(self, u):
            self.u = u

    card = Card()
    sensor = ScaledSensor(card, 300.0)
    assert sensor.read_y() == 750.0 and sensor.hardware_timed and sensor.sample_index == 7
    sensor.write_u(1.5)
    assert card.u == 1.5
    with pytest.raises(AttributeError):
        sensor.no_such_thing  # noqa: B018
    assert CE110.output_in_converter_volts
