"""The simulator's step worked out ahead with the command held (Simulator._predict) is the step it
would work out after the answer: the same messages, whether the answer keeps the command or not,
with or without the sensors' messages worked out ahead too."""

import math

import pytest

from sitl.vehicle.sim import Push, SimConfig, Simulator, motor_commands

HOVER = 0.52


def _commands(n: int) -> list[list[float]]:
    """Held for four steps, then changed, as the autopilot's control ticks do; and the changes a
    float comparison would miss or mistake: -0.0 after 0.0, NaN (commands 0), values past [0, 1]."""
    out = []
    for k in range(n):
        tick = k // 4
        u = HOVER + 0.05 * math.sin(0.7 * tick)
        out.append([u, u + 0.01, u - 0.01, u])
    out[40:48] = [[0.0] * 4] * 4 + [[-0.0] * 4] * 4
    out[60:64] = [[math.nan, 1.5, -0.2, HOVER]] * 4
    return out


def _fly(config: SimConfig, height: float, predict: bool, n: int) -> tuple[list, int, int, int]:
    """Each step's messages, the run loop's way (predict) or stepping only after the answer; how many
    steps the prediction served, of those how many with the sensors' messages, and how many
    predictions the answer voided."""
    sim = Simulator(config, log=lambda *_: None)
    sim.x[2] = height
    try:
        messages, served, sensors, voided = [], 0, 0, 0
        for cmd in _commands(n):
            messages.append([payload for _, payload in sim._messages()])
            sim._advance_world()
            if predict:
                sim._predict()
            sim.motors[:] = motor_commands(cmd)  # as _await_actuators takes the answer
            predicted = sim._predicted_for is not None
            sim._step()
            voided += predicted and sim._ahead is None
            served += sim._ahead is not None
            sensors += sim._ahead is not None and sim._ahead[2] is None
        return messages, served, sensors, voided
    finally:
        sim.link.close()


@pytest.mark.parametrize("config, height", [
    (SimConfig(link="udp:127.0.0.1:9"), 0.0),  # realistic world, rtk sensors, from the ground
    (SimConfig(link="udp:127.0.0.1:9"), 2.0),
    (SimConfig(link="udp:127.0.0.1:9", sensors="ideal", imu="instantaneous",
               pushes=(Push(0.05, (3.0, 0.0, -2.0), 0.1),)), 2.0),
    (SimConfig(link="udp:127.0.0.1:9", sensors="mocap", world="ideal", turbulence="none"), 2.0),
], ids=["realistic-rtk-ground", "realistic-rtk", "instantaneous-pushed", "ideal-mocap"])
def test_the_step_worked_out_ahead_gives_the_same_messages(config, height):
    n = 200
    ahead, served, sensors, voided = _fly(config, height, True, n)
    after, none, _, _ = _fly(config, height, False, n)
    assert none == 0
    assert served >= n // 2  # the held command's steps were served ahead
    assert served < n - n // 8  # and the changed ones were not
    # nor, once the changes' period shows, predicted: only the first changes and the odd ones
    assert 2 <= voided <= 8
    # in the air, the IMU-only steps with their sensors' messages too, not the others
    assert (0 < sensors < served) if height > 0 else sensors == 0
    assert ahead == after
