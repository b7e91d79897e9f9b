"""`quadpilot sim`: the simulated quadrotor, speaking PX4's simulator MAVLink interface.

Transport as Gazebo classic's and jMAVSim's: `--sim tcp:HOST:PORT` (the default, 4560+i) listens
for the autopilot, which connects, and waits for its HEARTBEAT before sending anything;
`--sim udp:HOST:PORT` sends to an autopilot listening there.

Each physics step (default 400 Hz) the simulator sends HIL_STATE_QUATERNION (truth) and HIL_SENSOR
(IMU every step; magnetometer and barometer at their own rates, flagged in fields_updated), and, as
the sensor profile has them, HIL_GPS and VISION_POSITION_ESTIMATE (sitl/vehicle/sensors.py: noise, biases,
latency, faults), to the autopilot's simulator port. HIL_GPS and VISION_POSITION_ESTIMATE carry
their time of validity, which is earlier than the step that delivers them by the sensor's latency. The autopilot answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS stamped with the
same time_usec; in lockstep the simulator does not step until that answer is in, re-sending the
sensors if an answer is lost (the same messages: a step's noise is drawn once). That makes a run a pure function of its inputs and seed, at any
speed: `--speed max` runs as fast as both processes can, `--speed F` paces simulated time at F times
wall-clock time. `--idle-speed F` paces it at F while the autopilot's answers say it is disarmed
(HIL_ACTUATOR_CONTROLS' mode, as Gazebo's PX4 plugin reads it): `quadpilot sitl --speed max` keeps
real time on the ground, where a ground station connects and talks in wall-clock time and a lockstep
at full speed would only burn a core and the log on simulated seconds nobody flies.

The accelerometer (`--imu`): `delta-v` (the default) reads the step's mean specific force, as a
delta-velocity IMU does, and so feels the ground's impulse at touchdown; `instantaneous` reads the
specific force at the sample's instant, as Gazebo's and RotorPy's IMUs do, and misses it.
The magnetometer reads the World Magnetic Model's field at home (autopilot/magnetic_field.py).
Float-precision truth for the log goes as LOCAL_POSITION_NED (from GPS_GLOBAL_ORIGIN, the home,
sent once a second) and ATTITUDE_QUATERNION, which PX4's simulator link does not read.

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

from autopilot import magnetic_field
from autopilot.airframe import GRAVITY, QUADX_1KG, Airframe
from autopilot.atmosphere import pressure_altitude_m
from autopilot.geometry import (DEFAULT_HOME, LocalProjection, body_rate_between, enu_ned_floats, enu_to_ned,
                                flu_frd_floats, quat_frames_floats, quat_to_rot_floats)
from autopilot.mavlink.link import Encoder, TcpLink, UdpLink, Waiter, mavlink, parse_endpoint
from autopilot.mavlink.ports import HOST, ports
from sitl.vehicle import dynamics
from sitl.vehicle.aero import MotorSpread
from sitl.vehicle.battery import Battery
from sitl.vehicle.wind import Wind
from sitl.vehicle.world import DEFAULT_WORLD, SPREAD_STREAM, WIND_STREAM, WORLDS
from sitl.vehicle.sensors import DEFAULT_PROFILE, PROFILES, Fault, SensorSuite, pressure_hpa

RESEND_AFTER_S = 0.2
TOUCHDOWN_Z = 0.1  # m: below this a step may touch down (it moves the vehicle by millimetres)
IMU_CONVENTIONS = ("delta-v", "instantaneous")
HIL_SENSOR_IMU = 0x3F  # fields_updated: accel and gyro
HIL_SENSOR_MAG = 0x1C0
HIL_SENSOR_BARO = 0x200 | 0x800 | 0x1000  # abs_pressure, pressure_alt, temperature
# Every step's messages are packed from their values (link.Encoder), not built as pymavlink objects
_HIL_STATE_QUATERNION = Encoder(mavlink.MAVLink_hil_state_quaternion_message)
_GPS_GLOBAL_ORIGIN = Encoder(mavlink.MAVLink_gps_global_origin_message)
_LOCAL_POSITION_NED = Encoder(mavlink.MAVLink_local_position_ned_message)
_ATTITUDE_QUATERNION = Encoder(mavlink.MAVLink_attitude_quaternion_message)
_HIL_GPS = Encoder(mavlink.MAVLink_hil_gps_message)
_VISION_POSITION_ESTIMATE = Encoder(mavlink.MAVLink_vision_position_estimate_message)
_HIL_SENSOR = Encoder(mavlink.MAVLink_hil_sensor_message)
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # in HIL_ACTUATOR_CONTROLS.mode


@dataclass(frozen=True)
class Push:
    """A constant external force (N, ENU) on the vehicle from t_s for duration_s: a gust, a bump."""

    t_s: float
    force_n: tuple[float, float, float]
    duration_s: float

    @staticmethod
    def parse(text: str) -> "Push":
        """'T:FX,FY,FZ:DURATION', e.g. '20:3,0,0:0.5' (3 N east for 0.5 s at t = 20 s)."""
        try:
            t, force, duration = text.split(":")
            fx, fy, fz = (float(v) for v in force.split(","))
            return Push(float(t), (fx, fy, fz), float(duration))
        except ValueError:
            raise ValueError(f"a push is T:FX,FY,FZ:DURATION (s, N ENU, s), not {text!r}") from None


@dataclass(frozen=True)
class SimConfig:
    link: str = ports(0).sim_endpoint  # tcp:HOST:PORT: listen there; udp:HOST:PORT: send to the autopilot there
    imu: str = "delta-v"  # IMU_CONVENTIONS
    rate_hz: float = 400.0
    speed: float | None = None  # None: lockstep as fast as possible; else sim seconds per wall second
    idle_speed: float | None = None  # the pace while the autopilot is disarmed (None: `speed` throughout)
    seed: int = 0
    home: tuple[float, float, float] = DEFAULT_HOME
    start_yaw_deg: float = 0.0  # MAVLink heading: 0 = north
    mass_scale: float = 1.0  # the truth vehicle's mass relative to the autopilot's airframe
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mean wind, m/s ENU (drag acts on airspeed)
    world: str = DEFAULT_WORLD  # world.WORLDS: the truth physics
    turbulence: str | None = None  # Dryden level (wind.TURBULENCE); None: the world's default
    pushes: tuple["Push", ...] = ()  # external force pulses (the paper's disturbance-rejection test)
    duration_s: float | None = None  # stop after this much simulated time (None: until signalled)
    sensors: str = DEFAULT_PROFILE  # sensor profile, sitl/vehicle/sensors.py PROFILES
    faults: tuple[Fault, ...] = ()  # scheduled sensor faults


class Pacer:
    """Holds `--speed F`: the steps keep to an absolute wall-clock schedule (within QUANTUM_S), so the
    factor cannot decay with the loop's jitter, and time the autopilot held the simulator (on the
    ground, waiting for a ground station) shifts the schedule instead of being caught up at full
    speed afterwards. Once per WINDOW_S of simulated time it says so if the machine fell more than
    SHORTFALL short of F over that window; `summary()` gives every window's factor at the end."""

    WINDOW_S = 10.0
    SHORTFALL = 0.03
    # How far (wall time) the run may be ahead of its schedule before it sleeps back onto it: a sleep
    # per 20 ms, not per step. Each wake from a sleep costs the two processes more CPU than the step's
    # work (a step's Python starts cold): a paced square took 23.3 -> 16.8 CPU-s, a disarmed
    # `sitl` ~0.3 -> 0.2 core. A ground station sees the world at most 20 ms early.
    QUANTUM_S = 0.02

    def __init__(self, speed: float, log, clock=time.monotonic, sleep=time.sleep, sim_s: float = 0.0,
                 held_s: float = 0.0):
        """The schedule from now, at sim_s with held_s held so far (a run that changes its pace)."""
        self.speed, self.log, self.clock, self.sleep = speed, log, clock, sleep
        now = self.clock()
        self.start = now - held_s - sim_s / speed  # the wall time the schedule puts simulated time 0 at
        self._window = (sim_s, now, held_s)  # sim time, wall time and held time at its start
        self.windows: list[float] = []  # the factor achieved over each whole window

    def pace(self, sim_s: float, held_s: float) -> None:
        """After the step that reached sim_s, with held_s of wall time held so far."""
        ahead = self.start + held_s + sim_s / self.speed - self.clock()
        t0, wall0, held0 = self._window
        window_ends = sim_s - t0 >= self.WINDOW_S
        if ahead > self.QUANTUM_S or (ahead > 0 and window_ends):  # a window is measured on the schedule
            self.sleep(ahead)
        if window_ends:
            now = self.clock()
            achieved = (sim_s - t0) / max(now - wall0 - (held_s - held0), 1e-9)
            self.windows.append(achieved)
            if achieved < self.speed * (1.0 - self.SHORTFALL):
                self.log(f"sim: cannot hold --speed {self.speed:g} here: x{achieved:.2f} over the last "
                         f"{sim_s - t0:.0f} s of simulated time (the processes need more than this machine gives)")
            self._window = (sim_s, now, held_s)

    def summary(self) -> str:
        if not self.windows:
            return f"paced x{self.speed:g}: no whole {self.WINDOW_S:g} s window"
        short = sum(w < self.speed * (1.0 - self.SHORTFALL) for w in self.windows)
        return (f"paced x{self.speed:g}: {self.WINDOW_S:g} s windows x{min(self.windows):.3f} to "
                f"x{max(self.windows):.3f}, {short} of {len(self.windows)} short by more than "
                f"{100 * self.SHORTFALL:g}%")


class Simulator:
    def __init__(self, config: SimConfig, airframe: Airframe = QUADX_1KG, log=print):
        self.config = config
        self.log = log
        if config.world not in WORLDS:
            raise ValueError(f"unknown world {config.world!r}; choose from {sorted(WORLDS)}")
        world = WORLDS[config.world]
        truth = airframe.scaled(config.mass_scale)
        spread = (MotorSpread.draw(np.random.default_rng([config.seed, SPREAD_STREAM])) if world.motor_spread
                  else MotorSpread())
        self.dynamics = dynamics.Dynamics(truth, world.effects, dt=1.0 / config.rate_hz, spread=spread)
        self.battery = Battery(truth) if world.battery else None
        self.turbulence = config.turbulence or world.turbulence
        self.wind = Wind(config.wind, self.turbulence, np.random.default_rng([config.seed, WIND_STREAM]),
                         1.0 / config.rate_hz)
        self._wind = tuple(float(v) for v in config.wind)  # over the next step
        self.dynamics.wind[:] = self._wind
        if config.sensors not in PROFILES:
            raise ValueError(f"unknown sensor profile {config.sensors!r}; choose from {sorted(PROFILES)}")
        self.rng = np.random.default_rng(config.seed)  # the only source of noise, drawn in step order
        self.projection = LocalProjection(*config.home)
        if config.imu not in IMU_CONVENTIONS:
            raise ValueError(f"unknown IMU convention {config.imu!r}; choose from {', '.join(IMU_CONVENTIONS)}")
        self.sensors = SensorSuite(PROFILES[config.sensors], self.rng, config.rate_hz, config.faults)
        self._field_enu = tuple(enu_to_ned(magnetic_field.field_ned_gauss(*config.home)).tolist())
        self._cached: tuple[int, list] | None = None
        # _predict()'s: the command it stepped with (its bytes), and (step, its messages, what its
        # sensors read of the truth, None when the messages include theirs)
        self._predicted_for: bytes | None = None
        self._command = b""  # the command's bytes, and the steps whose answers changed it (the last two)
        self._changes: tuple[int | None, int | None] = (None, None)
        self._ahead: tuple[int, list, tuple | None] | None = None
        self._mean_specific_force: list[float] | None = None  # over the last step, body FLU
        self._gyro_override: tuple[float, float, float] | None = None  # the touchdown step's levelling rate
        self._last_mag_frd = (0.0, 0.0, 0.0)
        self._last_baro = (pressure_hpa(config.home[2]), float(config.home[2]))
        yaw_enu = math.pi / 2 - math.radians(config.start_yaw_deg)
        # the state and the motor command are the dynamics' own arrays: stepped and written in place
        self.x, self.motors = self.dynamics.state, self.dynamics.command
        self.x[:] = dynamics.initial_state(self.dynamics.airframe, yaw=yaw_enu)
        self.step_index = 0
        self.scheme, self.autopilot = parse_endpoint(config.link)
        self.link = TcpLink(self.autopilot, listen=True) if self.scheme == "tcp" else UdpLink((HOST, 0))
        self._stop = False
        self.held_s = 0.0  # wall time spent waiting on steps that needed a re-send (a held or lost answer)
        self.foreign_frames = 0  # UDP: frames from anyone but the autopilot, ignored
        self.armed = False  # as the autopilot's last answer says
        self._waiter, self._poll = Waiter(), True  # the waits for its answers poll only at full speed (_pace)
        # worked out once, not per step
        self._step_us = round(1e6 / config.rate_hz)
        self._origin_every = round(config.rate_hz)  # GPS_GLOBAL_ORIGIN once a second
        self._instantaneous = config.imu == "instantaneous"

    @property
    def time_usec(self) -> int:
        # Integer microseconds from the step count: no float drift, identical on every run.
        return self.step_index * self._step_us

    def _push_force(self, t_us: int) -> tuple[float, float, float]:
        if not self.config.pushes:
            return (0.0, 0.0, 0.0)
        t = t_us * 1e-6
        total = [0.0, 0.0, 0.0]
        for push in self.config.pushes:
            if push.t_s <= t < push.t_s + push.duration_s:
                total = [a + b for a, b in zip(total, push.force_n)]
        return tuple(total)

    def stop(self, *_):
        self._stop = True

    def _advance_world(self) -> None:
        """The wind, the battery's rotor speed cap and the pushes over the coming step, from the state
        and the time now, and the sensors' noise of the next step (it depends on no state)."""
        self.sensors.prepare(self.step_index + 1)
        if self.config.pushes:
            self.dynamics.f_ext[:] = self._push_force(self.time_usec)
        xs = self.x.tolist()
        if self.wind.w20 > 0.0:
            mx, my, mz = self.wind.mean_floats
            ax, ay, az = xs[3] - mx, xs[4] - my, xs[5] - mz
            self._wind = self.wind.step(xs[2], math.sqrt(ax * ax + ay * ay + az * az))
            self.dynamics.wind[:] = self._wind
        if self.battery is not None:
            self.dynamics.rotor_speed_cap = self.battery.step(xs[dynamics.ROTOR_SPEED], self.dynamics.dt)

    def _predict(self) -> None:
        """The coming step and its messages with the motor command held, the world advanced: the
        autopilot changes its command at its control ticks (every fourth step at 400 Hz) and answers
        the steps between with the same one, so three steps in four need no answer for their physics
        and messages, which are then worked out while the autopilot thinks. The same arithmetic on
        the same inputs: if the answer's command is the same to the bit, _step keeps the step, else
        it steps again. The sensors' messages only where sampling them moves no sensor on (the IMU
        alone), and airborne, where no touchdown replaces the gyro's reading (_step). Not for a step
        whose answer is due to change the command (as far apart from the last change as that from
        the one before): it would be worked out for nothing."""
        before, last = self._changes
        if before is not None and self.step_index - last == last - before:
            return
        self.dynamics.predict()
        self._predicted_for = self.motors.tobytes()
        step = self.step_index + 1
        out, truth = self._truth(step, self.dynamics.next_state.tolist(), self.dynamics.mean_specific_force.tolist())
        if self.x[2] >= TOUCHDOWN_Z and self.sensors.reads_imu_only(step, step * self._step_us * 1e-6):
            out, truth = out + self._sensor_messages(step, None, *truth), None
        self._ahead = (step, out, truth)

    def _step(self) -> None:
        """One physics step with the answer's motor command, the world as _advance_world left it."""
        x = self.x
        q0 = x[dynamics.QUAT].tolist() if x[2] < TOUCHDOWN_Z else None
        command = self.motors.tobytes()
        if command != self._command:
            self._command, self._changes = command, (self._changes[1], self.step_index)
        if command != self._predicted_for:  # not _predict's step (the answer changed the command)
            self._ahead = None
            self.dynamics.predict()
        self._predicted_for = None
        self.dynamics.commit()
        self.step_index += 1
        # Touchdown levels the attitude within the step (dynamics.py's contact) and leaves no rate
        # behind: the gyro then reads the rate that turned it, as one integrating over the step
        # would, or an estimator keeps the tilt it landed with and reads gravity as acceleration.
        self._gyro_override = None
        if q0 is not None and x[2] == 0.0:
            q1 = x[dynamics.QUAT].tolist()
            if q1 != q0:
                self._gyro_override = body_rate_between(q0, q1, self.dynamics.dt)
        # --imu delta-v: the step's mean specific force, R^T (dv/dt - g), as a delta-velocity IMU
        # reads it: it then also feels the ground's impulse at touchdown, which the instantaneous
        # specific force misses (contact stops the vehicle between two samples).
        self._mean_specific_force = self.dynamics.mean_specific_force.tolist()

    # -- messages ------------------------------------------------------------------------------
    def _messages(self) -> list:
        """This step's messages as [(Encoder, payload), ...], made once: a resend repeats them (and
        draws no new noise)."""
        if self._cached is None or self._cached[0] != self.step_index:
            self._cached = (self.step_index, self._make_messages())
        return self._cached[1]

    def _make_messages(self) -> list:
        step, ahead = self.step_index, self._ahead
        if ahead is not None and ahead[0] == step:
            _, out, truth = ahead
        else:
            out, truth = self._truth(step, self.x.tolist(), self._mean_specific_force)
        self._ahead = None
        return out if truth is None else out + self._sensor_messages(step, self._gyro_override, *truth)

    def _truth(self, step: int, xs: list, mean_specific_force: list | None) -> tuple[list, tuple]:
        """Step `step`'s truth messages from its state (plain floats) and the mean specific force of
        the step that reached it, and what the sensors read of it (pos, vel, w, alt, accel_flu,
        field_body, yaw): a function of these alone, so that _predict can work them out ahead."""
        t_us = step * self._step_us
        # The state as plain floats: the frame swaps and field conversions below are the geometry
        # helpers' arithmetic without an array per value (the same doubles, so the same frames).
        pos, vel, q, w = xs[dynamics.POS], xs[dynamics.VEL], xs[dynamics.QUAT], xs[dynamics.OMEGA]
        q_ned = quat_frames_floats(q)
        rates_frd = flu_frd_floats(*w)
        accel_flu = mean_specific_force
        if accel_flu is None or self._instantaneous:
            accel_flu = self.dynamics.specific_force_body(np.array(xs), self.motors, wind=self._wind,
                                                          f_ext=self._push_force(t_us)).tolist()
        accel_frd = flu_frd_floats(*accel_flu)
        lat, lon, alt = self.projection.to_global(pos)
        vel_ned = enu_ned_floats(*vel)
        field_body, yaw = None, 0.0  # read only at the magnetometer's and the external position's rate
        if self.sensors.reads_attitude(step):
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_to_rot_floats(q)
            yaw = math.atan2(r10, r00)
            fx, fy, fz = self._field_enu
            field_body = (r00 * fx + r10 * fy + r20 * fz, r01 * fx + r11 * fy + r21 * fz,
                          r02 * fx + r12 * fy + r22 * fz)
        vn, ve, vd = vel_ned
        ax, ay, az = accel_frd
        out = [(_HIL_STATE_QUATERNION, _HIL_STATE_QUATERNION.payload(
            t_us, q_ned, *rates_frd, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            _int16(vn * 100), _int16(ve * 100), _int16(vd * 100), 0, 0,
            _int16(ax / GRAVITY * 1000), _int16(ay / GRAVITY * 1000), _int16(az / GRAVITY * 1000)))]
        # HIL_STATE_QUATERNION is PX4's truth message but quantised (1e-7 deg, mm, cm/s): the same
        # truth at float precision goes as messages PX4's simulator link ignores (ODOMETRY would be
        # external vision to it): local NED from the origin, and the attitude with FRD rates.
        t_ms = t_us // 1000
        if step % self._origin_every == 0:
            home = self.config.home
            out.append((_GPS_GLOBAL_ORIGIN, _GPS_GLOBAL_ORIGIN.payload(
                int(round(home[0] * 1e7)), int(round(home[1] * 1e7)), int(round(home[2] * 1000)), t_us)))
        out.append((_LOCAL_POSITION_NED, _LOCAL_POSITION_NED.payload(t_ms, *enu_ned_floats(*pos), *vel_ned)))
        out.append((_ATTITUDE_QUATERNION, _ATTITUDE_QUATERNION.payload(t_ms, *q_ned, *rates_frd, (0.0, 0.0, 0.0, 0.0))))
        return out, (pos, vel, w, alt, accel_flu, field_body, yaw)

    def _sensor_messages(self, step: int, gyro_override, pos, vel, w, alt: float, accel_flu, field_body,
                         yaw: float) -> list:
        """Step `step`'s sensor messages (HIL_GPS, VISION_POSITION_ESTIMATE, HIL_SENSOR) of the truth
        _truth read (the gyro's overridden at a touchdown): the sensors' state moves on here."""
        t_us = step * self._step_us
        gyro = w if gyro_override is None else gyro_override
        meas = self.sensors.sample(step, t_us * 1e-6, accel_flu, gyro, field_body, alt, pos, vel, yaw)
        out = []
        for fix in meas.gnss:
            f_lat, f_lon, f_alt = self.projection.to_global(fix.position)
            f_vel = enu_to_ned(fix.velocity)
            speed = math.hypot(f_vel[0], f_vel[1])
            cog = (math.degrees(math.atan2(f_vel[1], f_vel[0])) % 360.0) if speed > 0.05 else 0.0
            # eph/epv in cm, as PX4's simulator interface reads them (the standard deviation, not a DOP)
            out.append((_HIL_GPS, _HIL_GPS.payload(
                round(fix.t_valid * 1e6), fix.fix_type, int(round(f_lat * 1e7)), int(round(f_lon * 1e7)),
                int(round(f_alt * 1000)), max(1, round(fix.eph_m * 100)), max(1, round(fix.epv_m * 100)),
                _uint16(speed * 100), *(_int16(v * 100) for v in f_vel), int(round(cog * 100)) % 36000, 16)))
        for v in meas.vision:
            pos_ned = enu_to_ned(v.position)
            var = v.std_m ** 2
            cov = [math.nan] * 21
            cov[0] = cov[6] = cov[11] = var  # x, y, z variances of the upper-triangular pose covariance
            out.append((_VISION_POSITION_ESTIMATE, _VISION_POSITION_ESTIMATE.payload(
                round(v.t_valid * 1e6), *map(float, pos_ned), 0.0, 0.0, float(math.pi / 2 - v.yaw), cov, 0)))
        fields = HIL_SENSOR_IMU
        if meas.mag is not None:
            fields |= HIL_SENSOR_MAG
            self._last_mag_frd = flu_frd_floats(*meas.mag)
        if meas.baro_hpa is not None:
            fields |= HIL_SENSOR_BARO
            self._last_baro = (meas.baro_hpa, pressure_altitude_m(meas.baro_hpa))
        p, p_alt = self._last_baro
        out.append((_HIL_SENSOR, _HIL_SENSOR.payload(
            t_us, *flu_frd_floats(*meas.accel), *flu_frd_floats(*meas.gyro),
            *self._last_mag_frd, p, 0.0, p_alt, 20.0, fields, 0)))
        return out

    def _send_sensors(self) -> None:
        self.link.send_payloads(self._messages(), self.autopilot)

    def _await_actuators(self) -> bool:
        """Wait for the answer to the current HIL_SENSOR; False if asked to stop meanwhile."""
        t_us = self.time_usec
        start = time.monotonic()
        deadline = start + RESEND_AFTER_S
        resent = False
        while not self._stop:
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                self._send_sensors()  # lost on the way, or the autopilot is not up yet
                resent = True
                deadline = time.monotonic() + RESEND_AFTER_S
                continue
            # the descriptor, not the link: select() would ask the link's fileno() at every poll
            ready = self._waiter.wait([self.link.fileno()], timeout, poll=self._poll)
            if not ready:
                continue
            for msg, addr in self.link.receive(views=True):  # the answer's fields, no message object
                if self.scheme == "udp" and addr != self.autopilot:  # only the autopilot drives the motors
                    self.foreign_frames += 1
                    continue
                if msg.get_type() == "HIL_ACTUATOR_CONTROLS" and msg.time_usec == t_us:
                    self.motors[:] = motor_commands(msg.controls)
                    self.armed = msg.mode & _ARMED != 0
                    if resent:
                        self.held_s += time.monotonic() - start
                    return True
            if self.scheme == "tcp" and not self.link.connected:
                self.log("sim: the autopilot closed the connection")
                return False
        return False

    def _pace(self) -> Pacer | None:
        """The pace of the steps from now on (None: full speed): --idle-speed while the autopilot is
        disarmed, else --speed. Only at full speed do the waits for its answers poll: paced, steps are
        far apart."""
        cfg = self.config
        speed = cfg.speed if self.armed or cfg.idle_speed is None else cfg.idle_speed
        self._poll = speed is None
        return None if speed is None else Pacer(speed, self.log, sim_s=self.time_usec * 1e-6, held_s=self.held_s)

    def _await_autopilot(self) -> bool:
        """TCP: accept the autopilot's connection and wait for its HEARTBEAT, as Gazebo and jMAVSim do."""
        host, port = self.autopilot
        self.log(f"sim: waiting for the autopilot on tcp:{host}:{port}")
        while not self._stop:
            if not self.link.connected:
                self.link.accept(timeout=0.2)
                continue
            ready, _, _ = select.select([self.link], [], [], 0.2)
            if ready and any(msg.get_type() == "HEARTBEAT" for msg, _ in self.link.receive()):
                self.log(f"sim: autopilot connected from {self.link.peer[0]}:{self.link.peer[1]}")
                return True
        return False

    def run(self) -> int:
        cfg = self.config
        faults = "".join(f", fault {f.spec}" for f in cfg.faults)
        self.log(f"sim: world {cfg.world} (wind {','.join(f'{v:g}' for v in cfg.wind)} m/s, turbulence "
                 f"{self.turbulence}, seed {cfg.seed}), {cfg.rate_hz:.0f} Hz physics, sensors {cfg.sensors}, "
                 f"IMU {cfg.imu}{faults}, link {cfg.link}, "
                 f"{'lockstep max speed' if cfg.speed is None else f'lockstep paced x{cfg.speed:g}'}"
                 + (f", x{cfg.idle_speed:g} while disarmed" if cfg.idle_speed is not None else ""))
        if self.scheme == "tcp" and not self._await_autopilot():
            self.link.close()
            return 0
        wall_start = last_step = time.monotonic()
        pacer, paced_armed = self._pace(), self.armed
        end_step = None if cfg.duration_s is None else round(cfg.duration_s * cfg.rate_hz)
        while not self._stop and (end_step is None or self.step_index < end_step):
            self._send_sensors()
            # The wind and the battery over the coming step and the next step's sensor noise depend
            # on the state now or on nothing, not on the answer, and the step itself most often on
            # the command held: worked out while the autopilot computes it, off the lockstep's
            # critical path.
            self._advance_world()
            self._predict()
            if not self._await_actuators():
                break
            self._step()
            last_step = time.monotonic()
            if self.armed != paced_armed and cfg.idle_speed is not None:  # armed or disarmed: a new pace
                pacer, paced_armed = self._pace(), self.armed
                self.log(f"sim: {'armed' if self.armed else 'disarmed'} at t = {self.time_usec * 1e-6:.3f} s: "
                         + ("lockstep at full speed" if pacer is None else f"paced x{pacer.speed:g}"))
            if pacer is not None:
                pacer.pace(self.time_usec * 1e-6, self.held_s)
        self.link.close()
        # wall time spent stepping, without the steps the autopilot held (on the ground, waiting
        # for a ground station): what the real-time factor is of
        stepping = max(last_step - wall_start - self.held_s, 1e-9)
        self.log(f"sim: stopped at t = {self.time_usec / 1e6:.3f} s; {stepping:.3f} s of wall time stepping "
                 f"({self.time_usec / 1e6 / stepping:.2f}x real time), {self.held_s:.3f} s held"
                 + (f"; ignored: {self.link.bad_datagrams} bad datagrams, {self.foreign_frames} frames not from "
                    "the autopilot" if self.link.bad_datagrams or self.foreign_frames else "")
                 + (f"; {pacer.summary()}" if pacer is not None else ""))
        return 0


def motor_commands(controls) -> list[float]:
    """An answer's first four controls as the motors' commands: NaN commands 0, the rest is held to
    [0, 1] (nan_to_num and clip on 4 floats, -0.0 kept)."""
    return [(u if u <= 1.0 else 1.0) if u >= 0.0 else 0.0 for u in controls[:4]]


def _int16(value: float) -> int:
    """A MAVLink int16 field: a vehicle past its range (a crash, a divergence) saturates the
    message rather than stopping the simulator (NaN or infinity: 0)."""
    if -32768.0 <= value <= 32767.0:  # the common case first: one comparison, no clamps
        return round(value)
    return (32767 if value > 0 else -32768) if math.isfinite(value) else 0


def _uint16(value: float) -> int:
    return int(min(65535, max(0, round(value)))) if math.isfinite(value) else 0


def main(config: SimConfig) -> int:
    sim = Simulator(config)
    signal.signal(signal.SIGTERM, sim.stop)
    signal.signal(signal.SIGINT, sim.stop)
    return sim.run()
