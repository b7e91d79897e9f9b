"""GNSS, barometer and magnetometer synthesised from the simulator's ground truth, as PX4's
SENS_EN_GPSSIM, SENS_EN_BAROSIM and SENS_EN_MAGSIM do for simulators that send only the IMU
(Gazebo's minimal models, jMAVSim, RotorPy's PX4Multirotor).

Each is a parameter of PX4's name: 0 off, 1 on, 2 automatic (the default): on when the simulator has
sent no such measurement of its own in the first SILENCE_S of simulated time, nor since (GNSS: and no
external position either, which would be the position source). A simulator that has the sensor and
then goes silent is a fault (a GNSS dropout) that the estimator must see, so it is not filled in. Truth is the simulator's HIL_STATE_QUATERNION, converted
by the link (hil_bridge.py); noise comes from one seeded generator, drawn in step order, so a run stays
a function of its inputs. The figures are the simulator's `rtk` profile (sitl/vehicle/sensors.py):
RTK GNSS 10 Hz with 1 cm horizontal / 1.5 cm vertical white noise and 5 cm/s velocity noise, an MS5611
barometer at 50 Hz (0.012 hPa), a magnetometer at 100 Hz (4 mgauss) reading the World Magnetic
Model's field at the vehicle's position (magnetic_field.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from autopilot import magnetic_field
from autopilot.atmosphere import pressure_altitude_m, pressure_hpa
from autopilot.geometry import EARTH_RADIUS_M, quat_to_rot
from autopilot.msgs import BaroSample, GnssFix, MagSample
from autopilot.param_store import INT, ParamSpec

SILENCE_S = 1.0
MODES = ("off", "on", "auto")
SEED = 14  # fixed: the synthesised noise is the same on every run

PARAMS = tuple(
    ParamSpec(name, 2, 0, 2, INT, "", "estimation.synthetic",
              f"{what} synthesised from the simulator's truth: 0 off, 1 on, 2 when the simulator sends none",
              choices=MODES)
    for name, what in (("SENS_EN_GPSSIM", "GNSS"), ("SENS_EN_BAROSIM", "barometer"),
                       ("SENS_EN_MAGSIM", "magnetometer")))
KIND_OF_PARAM = {"SENS_EN_GPSSIM": "gnss", "SENS_EN_BAROSIM": "baro", "SENS_EN_MAGSIM": "mag"}


@dataclass(frozen=True)
class Truth:
    """What synthesis needs of HIL_STATE_QUATERNION, in the autopilot's units and frames."""

    t: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    velocity: tuple[float, float, float]  # m/s ENU
    quaternion: tuple[float, float, float, float]  # body FLU to world ENU


@dataclass(frozen=True)
class Noise:
    gnss_rate_hz: float = 10.0
    gnss_h_m: float = 0.01
    gnss_v_m: float = 0.015
    gnss_vel_m_s: float = 0.05
    baro_rate_hz: float = 50.0
    baro_hpa: float = 0.012
    mag_rate_hz: float = 100.0
    mag_gauss: float = 0.004


class SyntheticSensors:
    def __init__(self, params, noise: Noise = Noise(), seed: int = SEED):
        self.params, self.noise = params, noise
        self.rng = np.random.default_rng(seed)
        self._t0: float | None = None
        self._heard = {"gnss": -math.inf, "baro": -math.inf, "mag": -math.inf}
        self._next = {"gnss": -math.inf, "baro": -math.inf, "mag": -math.inf}
        self.active: dict[str, bool] = {"gnss": False, "baro": False, "mag": False}
        # Each kind's mode, read again when its parameter changes (_on runs three times a step)
        self._mode = {kind: MODES[int(params[name])] for name, kind in KIND_OF_PARAM.items()}
        # Every kind off for good (its mode off, or auto and the simulator sends its own): nothing to
        # look at until a parameter changes (the simulator that sends every sensor, ours, every step)
        self._silent = False
        params.subscribe(self._on_param)

    def _on_param(self, name: str, value: float) -> None:
        if name in KIND_OF_PARAM:
            self._mode[KIND_OF_PARAM[name]] = MODES[int(value)]
            self._silent = False

    def heard(self, kind: str, t: float) -> None:
        """The simulator sent a measurement of this kind ("gnss" for GNSS or external position)."""
        self._heard[kind] = max(self._heard[kind], t)

    def _on(self, kind: str, t: float) -> bool:
        mode = self._mode[kind]
        never = self._heard[kind] == -math.inf
        on = mode == "on" or (mode == "auto" and never and t - self._t0 >= SILENCE_S)
        self.active[kind] = on
        if not on or t + 1e-9 < self._next[kind]:
            return False
        rate = getattr(self.noise, f"{kind}_rate_hz")
        self._next[kind] = t + 1.0 / rate if self._next[kind] == -math.inf else self._next[kind] + 1.0 / rate
        return True

    def sample(self, t: float, truth: Callable[[], Truth]) -> list[tuple[str, object]]:
        """This step's synthesised measurements as (topic, message), GNSS first. `t`: the truth's time;
        `truth()` makes the truth, called only when something is synthesised (the simulator that
        sends every sensor, ours, then pays nothing for the conversion)."""
        n = self.noise
        if self._t0 is None:
            self._t0 = t
        if self._silent:
            return []
        gnss, mag, baro = self._on("gnss", t), self._on("mag", t), self._on("baro", t)
        out = []
        if not (gnss or mag or baro):
            self._silent = all(mode == "off" or (mode == "auto" and self._heard[kind] != -math.inf)
                               for kind, mode in self._mode.items())
            return out
        truth = truth()
        if gnss:
            e = self.rng.standard_normal(6)
            lat = truth.lat_deg + math.degrees(e[1] * n.gnss_h_m / EARTH_RADIUS_M)
            lon = truth.lon_deg + math.degrees(e[0] * n.gnss_h_m / (EARTH_RADIUS_M * math.cos(math.radians(truth.lat_deg))))
            vel = tuple(float(v + s * n.gnss_vel_m_s) for v, s in zip(truth.velocity, e[3:6]))
            out.append(("/sensors/gnss", GnssFix(t, lat, lon, truth.alt_m + float(e[2]) * n.gnss_v_m, vel, 3,
                                                 n.gnss_h_m, n.gnss_v_m)))
        if mag:
            north, east, down = magnetic_field.field_ned_gauss(round(truth.lat_deg, 2), round(truth.lon_deg, 2))
            body = quat_to_rot(np.asarray(truth.quaternion)).T @ np.array([east, north, -down])
            body = body + self.rng.standard_normal(3) * n.mag_gauss
            out.append(("/sensors/mag", MagSample(t, tuple(float(v) for v in body))))
        if baro:
            p = pressure_hpa(truth.alt_m) + float(self.rng.standard_normal()) * n.baro_hpa
            out.append(("/sensors/baro", BaroSample(t, p, pressure_altitude_m(p))))
        return out
