"""`--speed F` (sitl/vehicle/sim.py Pacer) on a fake clock: the schedule is absolute, a hold shifts
it, and a machine that cannot keep up is told so."""

from __future__ import annotations

import argparse

import pytest

from sitl import cli
from sitl.vehicle.sim import Pacer


class FakeClock:
    def __init__(self):
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds
        self.sleeps.append(seconds)


def fly(speed: float, step_cost_s: float, seconds: float, hold_at: float | None = None, hold_s: float = 0.0):
    clock, said = FakeClock(), []
    pacer = Pacer(speed, said.append, clock=clock, sleep=clock.sleep)
    held, dt = 0.0, 0.0025
    for k in range(1, round(seconds / dt) + 1):
        clock.now += step_cost_s
        if hold_at is not None and abs(k * dt - hold_at) < dt / 2:
            clock.now += hold_s
            held += hold_s
        pacer.pace(k * dt, held)
    said.append(pacer.summary())
    return clock.now - 100.0 - held, said, clock.sleeps


def test_a_sustainable_factor_is_held_exactly_and_quietly():
    wall, said, _ = fly(speed=5.0, step_cost_s=0.0002, seconds=60.0)
    assert abs(60.0 / wall - 5.0) < 1e-6
    assert said == ["paced x5: 10 s windows x5.000 to x5.000, 0 of 6 short by more than 3%"]


def test_it_sleeps_once_a_quantum_not_once_a_step():
    """Each wake costs the processes more than a step: the run goes up to QUANTUM_S ahead, then sleeps."""
    wall, _, sleeps = fly(speed=1.0, step_cost_s=0.0002, seconds=20.0)
    assert abs(20.0 / wall - 1.0) < 1e-6  # ends on a window: on the schedule
    assert sum(s <= Pacer.QUANTUM_S for s in sleeps) <= 2  # those putting the two windows' ends on it
    assert len(sleeps) <= 20.0 / Pacer.QUANTUM_S + 2  # a sleep a step would be 8,000


def test_a_hold_shifts_the_schedule_instead_of_a_catch_up_burst():
    wall, said, _ = fly(speed=2.0, step_cost_s=0.0002, seconds=40.0, hold_at=5.0, hold_s=3.0)
    assert abs(40.0 / wall - 2.0) < 1e-6  # the hold left out, the factor is still 2
    assert said == ["paced x2: 10 s windows x2.000 to x2.000, 0 of 4 short by more than 3%"]


def test_a_factor_the_machine_cannot_give_is_reported_per_window():
    wall, said, _ = fly(speed=10.0, step_cost_s=0.0005, seconds=30.0)  # at most x5 here
    assert abs(30.0 / wall - 5.0) < 1e-6
    *windows, summary = said
    assert len(windows) == 3 and all("cannot hold --speed 10" in s and "x5.00" in s for s in windows)
    assert summary == "paced x10: 10 s windows x5.000 to x5.000, 3 of 3 short by more than 3%"


def test_a_pace_begun_mid_run_schedules_from_there():
    """The simulator's pace changes at arming and disarming (--idle-speed): the new schedule starts where
    the run is, the time held so far included, instead of sleeping or racing to put the run's whole past
    on the new factor."""
    clock, said = FakeClock(), []
    pacer = Pacer(1.0, said.append, clock=clock, sleep=clock.sleep, sim_s=20.0, held_s=3.0)
    start, dt = clock.now, 0.0025
    for k in range(1, round(12.0 / dt) + 1):  # 12 s more at x1
        clock.now += 0.0002
        pacer.pace(20.0 + k * dt, 3.0)
    assert -1e-9 <= start + 12.0 - clock.now <= Pacer.QUANTUM_S  # on the schedule, or at most a quantum early
    assert pacer.summary() == "paced x1: 10 s windows x1.000 to x1.000, 0 of 1 short by more than 3%"


@pytest.mark.parametrize("text", ["nan", "inf", "0", "-1", "fast"])
def test_a_speed_that_is_not_max_or_a_positive_factor_is_refused(text):
    """--speed and --idle-speed take what a Pacer can schedule: NaN or inf would sleep forever or never."""
    with pytest.raises(argparse.ArgumentTypeError, match="--speed must be 'max' or a positive factor"):
        cli._speed(text)
    with pytest.raises(argparse.ArgumentTypeError, match="positive factor"):
        cli._positive_factor(text)
    assert cli._speed("max") == "max" and cli._speed("2.5") == "2.5" and cli._positive_factor("0.5") == 0.5
