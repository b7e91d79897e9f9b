"""`quadpilot sim`: the simulated quadrotor, speaking PX4's simulator MAVLink interface over UDP.

Each physics step (default 400 Hz) the simulator sends HIL_STATE_QUATERNION (truth) and HIL_SENSOR
(IMU, magnetometer, barometer; noise-free in this version), and HIL_GPS at 10 Hz, to the autopilot's
simulator port. The autopilot answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS stamped with the
same time_usec; in lockstep the simulator does not step until that answer is in, re-sending the
sensors if an answer is lost. That makes a run a pure function of its inputs and seed, at any
speed: `--speed max` runs as fast as both processes can, `--speed F` paces simulated time at F times
wall-clock time.

This module is the only place the simulator converts frames: dynamics are ENU/FLU, the wire is
NED/FRD (geometry.py).
"""

from __future__ import annotations

import math
import select
import signal
import time
from dataclasses import dataclass

import numpy as np

from autopilot.airframe import GRAVITY, QUADX_1KG, Airframe
from autopilot.geometry import (DEFAULT_HOME, LocalProjection, enu_to_ned, flu_to_frd,
                                quat_enu_flu_to_ned_frd, quat_to_rot)
from autopilot.mavlink.link import Address, UdpLink, mavlink
from sitl import dynamics

SIM_PORT = 4560
RESEND_AFTER_S = 0.2
GPS_PERIOD_S = 0.1
# Earth field at PX4's default home (Zurich), NED gauss (WMM: ~21 uT north, 1.5 uT east, 43 uT down).
MAG_NED_GAUSS = np.array([0.21, 0.015, 0.43])
SEA_LEVEL_HPA = 1013.25


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA troposphere: the barometer's pressure at an altitude above mean sea level."""
    return SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


@dataclass(frozen=True)
class SimConfig:
    autopilot: Address = ("127.0.0.1", SIM_PORT)
    rate_hz: float = 400.0
    speed: float | None = None  # None: lockstep as fast as possible; else sim seconds per wall second
    seed: int = 0
    home: tuple[float, float, float] = DEFAULT_HOME
    start_yaw_deg: float = 0.0  # MAVLink heading: 0 = north
    mass_scale: float = 1.0  # the truth vehicle's mass relative to the autopilot's airframe
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)  # constant wind, m/s ENU (drag acts on airspeed)
    duration_s: float | None = None  # stop after this much simulated time (None: until signalled)


class Simulator:
    def __init__(self, config: SimConfig, airframe: Airframe = QUADX_1KG, log=print):
        self.config = config
        self.log = log
        self.dynamics = dynamics.Dynamics(airframe.scaled(config.mass_scale), dt=1.0 / config.rate_hz)
        self.rng = np.random.default_rng(config.seed)  # the sensor models draw from this (noise-free now)
        self.projection = LocalProjection(*config.home)
        yaw_enu = math.pi / 2 - math.radians(config.start_yaw_deg)
        self.x = dynamics.initial_state(self.dynamics.airframe, yaw=yaw_enu)
        self.motors = np.zeros(4)
        self.step_index = 0
        self.link = UdpLink(("127.0.0.1", 0))
        self._stop = False

    @property
    def time_usec(self) -> int:
        # Integer microseconds from the step count: no float drift, identical on every run.
        return self.step_index * round(1e6 / self.config.rate_hz)

    def stop(self, *_):
        self._stop = True

    # -- messages ------------------------------------------------------------------------------
    def _messages(self) -> list:
        x, t_us = self.x, self.time_usec
        q_ned = quat_enu_flu_to_ned_frd(x[dynamics.QUAT])
        rates_frd = flu_to_frd(x[dynamics.OMEGA])
        accel_frd = flu_to_frd(self.dynamics.specific_force_body(x, self.motors, wind=self.config.wind))
        lat, lon, alt = self.projection.to_global(x[dynamics.POS])
        vel_ned = enu_to_ned(x[dynamics.VEL])
        rot_ned = quat_to_rot(q_ned)
        mag_frd = rot_ned.T @ MAG_NED_GAUSS
        out = [mavlink.MAVLink_hil_state_quaternion_message(
            t_us, [float(v) for v in q_ned], *map(float, rates_frd),
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            *(int(round(v * 100)) for v in vel_ned), 0, 0,
            *(int(round(a / GRAVITY * 1000)) for a in accel_frd))]
        if self.step_index % max(1, round(GPS_PERIOD_S * self.config.rate_hz)) == 0:
            speed = math.hypot(vel_ned[0], vel_ned[1])
            cog = (math.degrees(math.atan2(vel_ned[1], vel_ned[0])) % 360.0) if speed > 0.05 else 0.0
            out.append(mavlink.MAVLink_hil_gps_message(
                t_us, 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                30, 50, int(round(speed * 100)), *(int(round(v * 100)) for v in vel_ned),
                int(round(cog * 100)) % 36000, 16))
        p = pressure_hpa(alt)
        out.append(mavlink.MAVLink_hil_sensor_message(
            t_us, *map(float, accel_frd), *map(float, rates_frd), *map(float, mag_frd),
            p, 0.0, float(alt), 20.0, 0x1FFF, 0))
        return out

    def _send_sensors(self) -> None:
        for msg in self._messages():
            self.link.send(msg, self.config.autopilot)

    def _await_actuators(self) -> bool:
        """Wait for the answer to the current HIL_SENSOR; False if asked to stop meanwhile."""
        t_us = self.time_usec
        deadline = time.monotonic() + RESEND_AFTER_S
        while not self._stop:
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                self._send_sensors()  # lost on the way, or the autopilot is not up yet
                deadline = time.monotonic() + RESEND_AFTER_S
                continue
            ready, _, _ = select.select([self.link], [], [], timeout)
            if not ready:
                continue
            for msg, _addr in self.link.receive():
                if msg.get_type() == "HIL_ACTUATOR_CONTROLS" and msg.time_usec == t_us:
                    controls = np.array(msg.controls[:4], dtype=float)
                    self.motors = np.clip(np.nan_to_num(controls), 0.0, 1.0)
                    return True
        return False

    def run(self) -> int:
        cfg = self.config
        self.log(f"sim: {cfg.rate_hz:.0f} Hz physics, sending to {cfg.autopilot[0]}:{cfg.autopilot[1]}, "
                 f"{'lockstep max speed' if cfg.speed is None else f'lockstep paced x{cfg.speed:g}'}")
        wall_start = time.monotonic()
        end_step = None if cfg.duration_s is None else round(cfg.duration_s * cfg.rate_hz)
        while not self._stop and (end_step is None or self.step_index < end_step):
            self._send_sensors()
            if not self._await_actuators():
                break
            self.x = self.dynamics.step(self.x, self.motors, wind=cfg.wind)
            self.step_index += 1
            if cfg.speed is not None:
                ahead = wall_start + self.step_index / cfg.rate_hz / cfg.speed - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        self.link.close()
        self.log(f"sim: stopped at t = {self.time_usec / 1e6:.3f} s")
        return 0


def main(config: SimConfig) -> int:
    sim = Simulator(config)
    signal.signal(signal.SIGTERM, sim.stop)
    signal.signal(signal.SIGINT, sim.stop)
    return sim.run()
