"""Sensor models of the simulator: IMU, magnetometer, barometer, GNSS, external (motion-capture) position.

Pure module: truth in, measurements out, no MAVLink and no frames other than the simulator's (world
ENU, body FLU; sim.py converts at the wire). All randomness comes from the one numpy Generator the
simulator seeds, drawn in a fixed order every physics step, so a run is a function of its seed.

Noise models (Kalibr / rotors_simulator conventions, continuous densities made discrete at the
sample rate):

- IMU, every physics step: `meas = truth + bias + n`, n ~ N(0, density^2 * rate); the bias is a
  turn-on value drawn once, N(0, turn_on^2), plus a random walk b += N(0, rw^2 / rate).
- Magnetometer at `rate_hz`: the home field rotated into the body, plus white noise (gauss).
- Barometer at `rate_hz`: ISA pressure of (altitude + turn-on offset + drift) plus white noise; the
  drift is a random walk (m/sqrt(s)), standing for weather and temperature.
- GNSS at `rate_hz`: position error = white + first-order Gauss-Markov (correlation time `gm_tau_s`,
  steady-state sigma `gm_*`), the slowly wandering error of a real receiver; velocity error white.
  A fix is delivered `latency_s` after its time of validity, and stamped with that time (a receiver
  reports its fix epoch). Reported accuracy (eph/epv) is the model's total standard deviation.
- External position (VISION_POSITION_ESTIMATE) at `rate_hz`: white noise, latency, stamped likewise.

Profiles (name -> figures; sources in each profile's `source`):

| profile | IMU | GNSS position | ext. position | for |
|---|---|---|---|---|
| ideal | none | exact, 10 Hz | - | controller work: what the truth estimator gave |
| mocap | ADIS16448 | - | 5 mm, 100 Hz, 10 ms | an indoor lab with Vicon/OptiTrack |
| rtk | ADIS16448 | 1 cm h / 1.5 cm v, 10 Hz, 50 ms | - | outdoor precise flight (u-blox ZED-F9P) |
| gps | ADIS16448 | ~1 m h / ~2 m v wandering, 5 Hz, 120 ms | - | a standard GNSS receiver (u-blox M9N, PX4 gazebo) |

Faults (`Fault`, parsed from `KIND@START[:DURATION][=VALUE]`, times in simulated seconds from the
simulator's start): gnss_dropout (no fixes), gnss_stuck (the last fix repeated), gnss_bias (position
offset, VALUE = e,n,u m, default 5,0,0), vision_dropout, baro_stuck, baro_bias (VALUE m, default 5),
mag_stuck, mag_bias (VALUE = x,y,z gauss body, default 0.2,0,0).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from autopilot.atmosphere import pressure_hpa  # noqa: F401  (also this module's API)
from sitl.vehicle.normals import Normals



@dataclass(frozen=True)
class ImuModel:
    accel_noise_density: float = 0.0  # m/s^2/sqrt(Hz)
    accel_bias_rw: float = 0.0  # m/s^3/sqrt(Hz)
    accel_turn_on: float = 0.0  # m/s^2, 1 sigma per axis
    gyro_noise_density: float = 0.0  # rad/s/sqrt(Hz)
    gyro_bias_rw: float = 0.0  # rad/s^2/sqrt(Hz)
    gyro_turn_on: float = 0.0  # rad/s, 1 sigma per axis


@dataclass(frozen=True)
class MagModel:
    rate_hz: float = 100.0
    noise_gauss: float = 0.0  # per sample, 1 sigma per axis


@dataclass(frozen=True)
class BaroModel:
    rate_hz: float = 50.0
    noise_hpa: float = 0.0  # per sample
    drift_m_sqrt_s: float = 0.0  # random walk of the height error
    turn_on_m: float = 0.0  # 1 sigma offset of the baro height at start


@dataclass(frozen=True)
class GnssModel:
    enabled: bool = True
    rate_hz: float = 10.0
    latency_s: float = 0.0
    white_h_m: float = 0.0
    white_v_m: float = 0.0
    gm_h_m: float = 0.0  # steady-state sigma of the wandering error, per horizontal axis
    gm_v_m: float = 0.0
    gm_tau_s: float = 60.0
    vel_noise_m_s: float = 0.0
    fix_type: int = 3  # GPS_FIX_TYPE: 3 3D fix, 6 RTK fixed

    @property
    def eph_m(self) -> float:
        return math.hypot(self.white_h_m, self.gm_h_m)

    @property
    def epv_m(self) -> float:
        return math.hypot(self.white_v_m, self.gm_v_m)


@dataclass(frozen=True)
class VisionModel:
    enabled: bool = False
    rate_hz: float = 100.0
    latency_s: float = 0.0
    noise_m: float = 0.0
    yaw_noise_rad: float = 0.0


@dataclass(frozen=True)
class SensorProfile:
    name: str
    description: str
    source: str
    imu: ImuModel = ImuModel()
    mag: MagModel = MagModel()
    baro: BaroModel = BaroModel()
    gnss: GnssModel = GnssModel()
    vision: VisionModel = VisionModel()


# IMU: noise densities of PX4 SITL gazebo's IMU plugin (rotors_simulator's "ADIS16448" defaults, twice
# the datasheet's 0.23 mg/sqrt(Hz) and 0.0135 deg/s/sqrt(Hz)); gyro turn-on bias 0.5 deg/s as there.
# Bias random walks from the ADIS16448 datasheet's in-run bias stability (0.25 mg, 14.5 deg/h): the
# gazebo figures (0.006 m/s^3/sqrt(Hz)) would make the accelerometer bias wander 5 mg a minute, 20x
# the datasheet. Accelerometer turn-on bias: what PX4's six-position calibration leaves, 2 mg (parts
# are +-20..50 mg before calibration). It matters: in flight at constant heading the accelerometer
# bias cannot be told from tilt (nor, through the field's dip, from yaw): 2 mg is ~0.1 deg of tilt.
MEMS_IMU = ImuModel(accel_noise_density=2.0 * 2.0e-3, accel_bias_rw=5e-4, accel_turn_on=0.02,
                    gyro_noise_density=2.0 * 35.0 / 3600.0 / 180.0 * math.pi,
                    gyro_bias_rw=1e-5, gyro_turn_on=0.5 / 180.0 * math.pi)
# Magnetometer: 100 Hz, 4 mgauss per sample (gazebo magnetometer plugin: 0.4 mgauss/sqrt(Hz) at 100 Hz).
MEMS_MAG = MagModel(rate_hz=100.0, noise_gauss=0.004)
# Barometer: MS5611 datasheet, 0.012 mbar RMS at OSR 4096 (about 0.1 m); 50 Hz; drift of weather and
# temperature as a random walk of 1 cm/sqrt(s) (~8 cm a minute); turn-on offset 1 m (QNH, calibration).
MEMS_BARO = BaroModel(rate_hz=50.0, noise_hpa=0.012, drift_m_sqrt_s=0.01, turn_on_m=1.0)

PROFILES: dict[str, SensorProfile] = {p.name: p for p in (
    SensorProfile("ideal", "noise-free sensors, exact GNSS at 10 Hz: the state as the truth estimator gave it",
                  "none: exact values"),
    SensorProfile("mocap", "motion capture (5 mm, 100 Hz, 10 ms) as VISION_POSITION_ESTIMATE; no GNSS",
                  "Vicon/OptiTrack marker precision is sub-mm, 5 mm allows for the rigid-body fit and "
                  "calibration; latency 10 ms typical of a mocap-to-autopilot link; IMU, mag, baro as rtk",
                  imu=MEMS_IMU, mag=MEMS_MAG, baro=MEMS_BARO, gnss=GnssModel(enabled=False),
                  vision=VisionModel(enabled=True, rate_hz=100.0, latency_s=0.01, noise_m=0.005,
                                      yaw_noise_rad=math.radians(0.5))),
    SensorProfile("rtk", "RTK GNSS (1 cm horizontal, 1.5 cm vertical, 10 Hz, 50 ms latency)",
                  "u-blox ZED-F9P datasheet: RTK 0.01 m + 1 ppm CEP horizontal, velocity 0.05 m/s, "
                  "navigation rate up to 20 Hz; IMU gazebo ADIS16448 defaults (accel offset after "
                  "calibration), magnetometer gazebo plugin, barometer MS5611",
                  imu=MEMS_IMU, mag=MEMS_MAG, baro=MEMS_BARO,
                  gnss=GnssModel(rate_hz=10.0, latency_s=0.05, white_h_m=0.008, white_v_m=0.012, gm_h_m=0.004,
                                 gm_v_m=0.008, gm_tau_s=60.0, vel_noise_m_s=0.03, fix_type=6)),
    SensorProfile("gps", "standard GNSS (~1 m horizontal, ~2 m vertical, wandering; 5 Hz, 120 ms latency)",
                  "u-blox NEO-M9N datasheet: 1.5 m CEP horizontal, velocity 0.05 m/s; PX4 SITL gazebo "
                  "GPS plugin: 5 Hz, 0.12 s delay, 60 s correlation time of the random-walk error",
                  imu=MEMS_IMU, mag=MEMS_MAG, baro=MEMS_BARO,
                  gnss=GnssModel(rate_hz=5.0, latency_s=0.12, white_h_m=0.2, white_v_m=0.4, gm_h_m=1.0,
                                 gm_v_m=2.0, gm_tau_s=60.0, vel_noise_m_s=0.1, fix_type=3)),
)}
# The default: rtk. It is realistic (noise, biases, latency, a real estimator in the loop) yet accurate
# enough that tracking figures still measure the controller, which is what this product compares; gps
# shows what a hobby receiver does to them, mocap is the lab setup.
DEFAULT_PROFILE = "rtk"

FAULT_KINDS = {  # kind -> default value
    "gnss_dropout": None, "gnss_stuck": None, "gnss_bias": (5.0, 0.0, 0.0),
    "vision_dropout": None, "baro_stuck": None, "baro_bias": 5.0, "mag_stuck": None, "mag_bias": (0.2, 0.0, 0.0),
}


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float = math.inf
    value: tuple[float, ...] | float | None = None

    @property
    def spec(self) -> str:
        """The text `parse` reads back."""
        out = f"{self.kind}@{self.start_s:g}" + (f":{self.duration_s:g}" if math.isfinite(self.duration_s) else "")
        if self.value is not None:
            out += "=" + ",".join(f"{v:g}" for v in np.atleast_1d(self.value))
        return out

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s

    @classmethod
    def parse(cls, text: str) -> Fault:
        """`KIND@START[:DURATION][=VALUE]`, e.g. gnss_dropout@30:5, gnss_bias@20:10=3,0,0, baro_stuck@15."""
        try:
            head, _, value_text = text.partition("=")
            kind, _, when = head.partition("@")
            if kind not in FAULT_KINDS:
                raise ValueError(f"unknown fault {kind!r}; kinds: {', '.join(FAULT_KINDS)}")
            start_text, _, duration_text = when.partition(":")
            start = float(start_text)
            duration = float(duration_text) if duration_text else math.inf
            default = FAULT_KINDS[kind]
            value = default
            if value_text:
                numbers = tuple(float(v) for v in value_text.split(","))
                if default is None or (isinstance(default, tuple) and len(numbers) != len(default)) \
                        or (isinstance(default, float) and len(numbers) != 1):
                    raise ValueError(f"{kind} takes {'no value' if default is None else 'a value like ' + str(default)}")
                value = numbers if isinstance(default, tuple) else numbers[0]
            if start < 0 or duration <= 0:
                raise ValueError("start must be >= 0 and duration > 0")
        except ValueError as exc:
            raise ValueError(f"bad fault {text!r} (KIND@START[:DURATION][=VALUE]): {exc}") from None
        return cls(kind, start, duration, value)


@dataclass(frozen=True)
class GnssMeasurement:
    t_valid: float  # s, time of validity (the fix epoch)
    position: np.ndarray  # m, ENU from home
    velocity: np.ndarray  # m/s, ENU
    eph_m: float
    epv_m: float
    fix_type: int


@dataclass(frozen=True)
class VisionMeasurement:
    t_valid: float
    position: np.ndarray  # m, ENU from home
    yaw: float  # rad, ENU
    std_m: float


@dataclass(slots=True)
class SensorOutput:
    """One physics step's readings. mag and baro are None when the sensor has no new sample."""

    accel: tuple[float, float, float]  # m/s^2, body FLU
    gyro: tuple[float, float, float]  # rad/s, body FLU
    mag: tuple[float, float, float] | None = None  # gauss, body FLU
    baro_hpa: float | None = None
    gnss: Sequence[GnssMeasurement] = ()
    vision: Sequence[VisionMeasurement] = ()


class SensorSuite:
    """Every sensor of the vehicle; `sample` is called once per physics step, in step order.

    A step's noise depends on no truth: `prepare(step)` draws it and works out what follows from it
    alone (the biases' walk, the noise terms, the schedule), so that a caller can do that before the
    truth is known (the simulator does it while the autopilot computes its answer); `sample`
    prepares its step itself when that was not done. Either way the same draws, in the same order.
    A step that reads_imu_only() may be sampled again, for another truth: the same noise is added."""

    def __init__(self, profile: SensorProfile, rng: np.random.Generator, rate_hz: float,
                 faults: tuple[Fault, ...] = (), home_alt_m: float = 0.0):
        self.profile = profile
        self.rng = rng
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.faults = tuple(faults)
        self.home_alt_m = home_alt_m
        imu = profile.imu
        # the IMU's per-step arithmetic is on floats (three of them; numpy's calls cost more than the sums)
        self._accel_bias = tuple((rng.standard_normal(3) * imu.accel_turn_on).tolist())
        self._gyro_bias = tuple((rng.standard_normal(3) * imu.gyro_turn_on).tolist())
        self.baro_error_m = float(rng.standard_normal()) * profile.baro.turn_on_m
        self.gnss_gm = np.zeros(3)  # the Gauss-Markov position error, ENU
        g = profile.gnss
        if g.enabled and g.gm_tau_s > 0:  # start in the steady state
            self.gnss_gm = rng.standard_normal(3) * np.array([g.gm_h_m, g.gm_h_m, g.gm_v_m])
        self._normals = Normals(rng)  # every draw from here on, in the same order
        self._imu_sigma = (np.array([imu.accel_noise_density] * 3 + [imu.gyro_noise_density] * 3)
                           * math.sqrt(rate_hz)).tolist()
        self._imu_rw = (np.array([imu.accel_bias_rw] * 3 + [imu.gyro_bias_rw] * 3) / math.sqrt(rate_hz)).tolist()
        self._gnss_queue: deque[tuple[float, GnssMeasurement]] = deque()
        self._vision_queue: deque[tuple[float, VisionMeasurement]] = deque()
        self._last_gnss: GnssMeasurement | None = None
        self._last_mag: tuple[float, float, float] | None = None
        self._last_baro: float | None = None
        self._every_mag, self._every_baro, self._every_gnss, self._every_vision = (
            max(1, round(rate_hz / rate)) for rate in
            (profile.mag.rate_hz, profile.baro.rate_hz, profile.gnss.rate_hz, profile.vision.rate_hz))
        self._gnss_on, self._vision_on = profile.gnss.enabled, profile.vision.enabled
        # what prepare() left for sample(): the step, and its noise terms (None: no sample of that sensor)
        self._prepared: int | None = None
        self._imu_terms = self._mag_noise = self._baro_noise = self._gnss_noise = self._vision_noise = None

    accel_bias = property(lambda self: np.array(self._accel_bias), doc="accelerometer bias now, m/s^2 body FLU")
    gyro_bias = property(lambda self: np.array(self._gyro_bias), doc="gyro bias now, rad/s body FLU")

    def fault(self, kind: str, t: float) -> Fault | None:
        for f in self.faults:
            if f.kind == kind and f.active(t):
                return f
        return None

    def reads_attitude(self, step: int) -> bool:
        """Whether sample(step) reads field_body and yaw (the magnetometer's and the external
        position's steps): the caller need not work them out for the others."""
        return step % self._every_mag == 0 or (self._vision_on and step % self._every_vision == 0)

    def reads_imu_only(self, step: int, t: float) -> bool:
        """Whether sample(step) at time t reads the IMU alone (no other sensor samples, no measurement
        is due for delivery) and so moves no sensor's state on: the simulator samples such a step
        ahead, for the truth it expects, and again if the truth turns out otherwise."""
        if self._prepared != step:
            self.prepare(step)
        return (self._mag_noise is None and self._baro_noise is None and self._gnss_noise is None
                and self._vision_noise is None and not _due(self._gnss_queue, t) and not _due(self._vision_queue, t))

    def prepare(self, step: int) -> None:
        """Step `step`'s draws and what follows from them alone (see the class)."""
        # IMU: 6 white noise, 6 bias increments, always drawn, in this order. The arithmetic is written
        # out per axis (b + d * r, and in sample a + b + d * s, as a loop over the axes would do it).
        n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11 = self._normals.take(12)
        s0, s1, s2, s3, s4, s5 = self._imu_sigma
        r0, r1, r2, r3, r4, r5 = self._imu_rw
        b0, b1, b2 = self._accel_bias
        b0, b1, b2 = self._accel_bias = (b0 + n6 * r0, b1 + n7 * r1, b2 + n8 * r2)
        g0, g1, g2 = self._gyro_bias
        g0, g1, g2 = self._gyro_bias = (g0 + n9 * r3, g1 + n10 * r4, g2 + n11 * r5)
        self._imu_terms = (b0, b1, b2, n0 * s0, n1 * s1, n2 * s2, g0, g1, g2, n3 * s3, n4 * s4, n5 * s5)
        self._mag_noise = None
        if step % self._every_mag == 0:
            sigma = self.profile.mag.noise_gauss
            d0, d1, d2 = self._normals.take(3)
            self._mag_noise = (d0 * sigma, d1 * sigma, d2 * sigma)
        self._baro_noise = None
        if step % self._every_baro == 0:
            b = self.profile.baro
            self.baro_error_m += self._normals.one() * b.drift_m_sqrt_s * math.sqrt(self._every_baro * self.dt)
            self._baro_noise = self._normals.one() * b.noise_hpa
        self._gnss_noise = None
        if self._gnss_on and step % self._every_gnss == 0:
            g = self.profile.gnss
            n = np.array(self._normals.take(9))  # 3 Gauss-Markov increments, 3 position white, 3 velocity white
            if g.gm_tau_s > 0:
                period = self._every_gnss * self.dt
                a = math.exp(-period / g.gm_tau_s)
                sigma = np.array([g.gm_h_m, g.gm_h_m, g.gm_v_m]) * math.sqrt(1.0 - a * a)
                self.gnss_gm = a * self.gnss_gm + sigma * n[0:3]
            self._gnss_noise = (n[3:6] * np.array([g.white_h_m, g.white_h_m, g.white_v_m]), n[6:9] * g.vel_noise_m_s)
        self._vision_noise = None
        if self._vision_on and step % self._every_vision == 0:
            v = self.profile.vision
            n = np.array(self._normals.take(4))
            self._vision_noise = (n[:3] * v.noise_m, n[3] * v.yaw_noise_rad)
        self._prepared = step

    def sample(self, step: int, t: float, accel_true, gyro_true, field_body, alt_amsl_m: float,
               position, velocity, yaw: float) -> SensorOutput:
        """Step `step`'s readings of the truth: field_body (gauss, body FLU) and yaw (rad, ENU) are
        read only at the steps reads_attitude() names."""
        if self._prepared != step:
            self.prepare(step)
        b0, b1, b2, e0, e1, e2, g0, g1, g2, e3, e4, e5 = self._imu_terms
        ax, ay, az = accel_true
        wx, wy, wz = gyro_true
        out = SensorOutput((ax + b0 + e0, ay + b1 + e1, az + b2 + e2), (wx + g0 + e3, wy + g1 + e4, wz + g2 + e5))
        if self._mag_noise is not None:
            out.mag = self._mag(t, field_body, self._mag_noise)
        if self._baro_noise is not None:
            out.baro_hpa = self._baro(t, alt_amsl_m, self._baro_noise)
        if self._gnss_on:
            if self._gnss_noise is not None:
                self._sample_gnss(t, np.asarray(position), np.asarray(velocity), *self._gnss_noise)
            if self._gnss_queue:
                out.gnss = _release(self._gnss_queue, t)
        if self._vision_on:
            if self._vision_noise is not None:
                self._sample_vision(t, np.asarray(position), yaw, *self._vision_noise)
            if self._vision_queue:
                out.vision = _release(self._vision_queue, t)
        return out

    def _mag(self, t: float, field_body, noise) -> tuple[float, float, float]:
        (f0, f1, f2), (e0, e1, e2) = field_body, noise
        m = (f0 + e0, f1 + e1, f2 + e2)
        if self.fault("mag_stuck", t) and self._last_mag is not None:
            return self._last_mag
        bias = self.fault("mag_bias", t)
        if bias is not None:
            m = tuple(a + b for a, b in zip(m, bias.value))
        self._last_mag = m
        return m

    def _baro(self, t: float, alt_amsl_m: float, noise: float) -> float:
        height = alt_amsl_m + self.baro_error_m
        bias = self.fault("baro_bias", t)
        if bias is not None:
            height += bias.value
        p = pressure_hpa(height) + noise
        if self.fault("baro_stuck", t) and self._last_baro is not None:
            return self._last_baro
        self._last_baro = p
        return p

    def _sample_gnss(self, t: float, position: np.ndarray, velocity: np.ndarray, position_noise: np.ndarray,
                     velocity_noise: np.ndarray) -> None:
        g = self.profile.gnss
        pos = position + self.gnss_gm + position_noise
        vel = velocity + velocity_noise
        if self.fault("gnss_dropout", t):
            return
        if self.fault("gnss_stuck", t) and self._last_gnss is not None:
            last = self._last_gnss
            fix = replace(last, t_valid=t)
        else:
            bias = self.fault("gnss_bias", t)
            if bias is not None:
                pos = pos + np.array(bias.value)
            fix = GnssMeasurement(t, pos, vel, g.eph_m, g.epv_m, g.fix_type)
            self._last_gnss = fix
        self._gnss_queue.append((t + g.latency_s, fix))

    def _sample_vision(self, t: float, position: np.ndarray, yaw: float, position_noise: np.ndarray,
                       yaw_noise) -> None:
        v = self.profile.vision
        if self.fault("vision_dropout", t):
            return
        meas = VisionMeasurement(t, position + position_noise, yaw + yaw_noise, v.noise_m)
        self._vision_queue.append((t + v.latency_s, meas))


def _due(queue: deque, t: float) -> bool:
    """Whether the queue's first measurement is to be delivered by time t."""
    return bool(queue) and queue[0][0] <= t + 1e-9


def _release(queue: deque, t: float) -> list:
    out = []
    while _due(queue, t):
        out.append(queue.popleft()[1])
    return out
