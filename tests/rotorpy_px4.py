"""RotorPy's own PX4 simulator, unmodified: `rotorpy.vehicles.px4_multirotor.PX4Multirotor` with its
`px4_sihsim_quadx_params`, stepped as RotorPy's examples do. Run as a process by the tests:

    python tests/rotorpy_px4.py PORT DURATION_S TRUTH_CSV

It listens on tcp:localhost:PORT (tcpin, as it would for PX4), waits for the autopilot's heartbeat,
then steps at RATE_HZ for DURATION_S of simulated time, writing its true state (t, x, y, z, vz, armed
rotor speeds) to TRUTH_CSV every step: the heights the test asserts come from RotorPy itself. SIGUSR1
(the test's, once the flight has landed) ends the run STOP_AFTER_S of simulated time later: RotorPy
steps at about half real time under the suite's load, so flying out a margin sized for a slow start
took a minute.
"""

from __future__ import annotations

import csv
import signal
import sys

import numpy as np


RATE_HZ = 100.0
STOP_AFTER_S = 5.0


def main(port: int, duration_s: float, truth_csv: str) -> int:
    np.random.seed(0)  # RotorPy's IMU noise comes from numpy's global generator
    from rotorpy.vehicles.px4_multirotor import PX4Multirotor
    from rotorpy.vehicles.px4_sihsim_quadx_params import quad_params

    # RK45 rather than the default Radau (a constructor option): 7x faster here, the same flight.
    vehicle = PX4Multirotor(quad_params, mavlink_url=f"tcpin:localhost:{port}", integrator_kwargs={"method": "RK45"})
    state, dt = vehicle.initial_state, 1.0 / RATE_HZ
    control = {"cmd_motor_speeds": np.zeros(4)}
    k, steps = 0, int(round(duration_s / dt))

    def stop_soon(signum, frame):
        nonlocal steps
        steps = min(steps, k + int(round(STOP_AFTER_S / dt)))

    signal.signal(signal.SIGUSR1, stop_soon)
    with open(truth_csv, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["t", "x", "y", "z", "vz", "rotor_speed_mean"])
        while k < steps:
            state = vehicle.step(state, control, dt)
            if k % 2 == 0:
                out.writerow([f"{vehicle.t:.4f}", *(f"{v:.5f}" for v in state["x"]), f"{state['v'][2]:.5f}",
                              f"{float(np.mean(state['rotor_speeds'])):.2f}"])
            k += 1
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]))
