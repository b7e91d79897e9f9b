"""The land detector, as PX4's MulticopterLandDetector: ground contact, then maybe landed, then landed.

Not from the estimate alone: an estimate can sink through the ground (an accelerometer that reports
the instantaneous specific force misses the touchdown impulse) while the vehicle sits on it, or read
"on the ground" in the air. The physical evidence is the thrust/acceleration mismatch: in the air the
accelerometer's body-z specific force is what the rotors give, T/m; on the ground the contact carries
the weight that low thrust does not, so the accelerometer reads about g while T/m is well below it.

Each IMU sample (no I/O, the commander node feeds it):
- supported: a descent is commanded (the landing phase), the vehicle is not climbing by its estimate
  (as PX4's ground contact requires no vertical movement; a sinking estimate is what support corrects),
  the vertical acceleration is small and the specific force exceeds T/m by GROUND_MISMATCH_M_S2 (the
  estimator then knows the vehicle is not sinking: estimation/node.py fuses zero vertical velocity).
  T passes through the same low-pass as the specific force: a thrust cut (LAND while climbing) would
  otherwise read, for the filter's lag, as a mismatch in the air;
- ground contact: supported, and the estimated vertical speed is small;
- maybe landed: ground contact with low thrust (below LOW_THRUST_FRACTION of hover) and no rotation;
- landed: maybe landed without a break for DWELL_S, the touchdown the commander disarms on.

T is the rotors' thrust, the mixer's command passed through the motors' first-order lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.airframe import GRAVITY, Airframe
from autopilot.msgs import ControlInput, ImuSample, LandDetected, VehicleState

VERTICAL_SPEED_MAX_M_S = 0.25  # PX4's LNDMC_Z_VEL_MAX
VERTICAL_ACCEL_MAX_M_S2 = 2.0
ROTATION_MAX_RAD_S = math.radians(20.0)  # PX4's LNDMC_ROT_MAX
GROUND_MISMATCH_M_S2 = 2.0  # specific force above T/m: the ground carries at least 20% of the weight
LOW_THRUST_FRACTION = 0.8
DWELL_S = 0.5  # PX4 needs each stage for a while too (LNDMC_TRIG_TIME)
ACCEL_FILTER_S = 0.05  # the specific force is low-passed against vibration and single samples


@dataclass
class LandDetector:
    airframe: Airframe

    def __post_init__(self):
        self.thrust_n: float | None = None  # the rotors' thrust, lagged (from the first command)
        self.thrust_f_n: float | None = None  # that thrust through the specific force's low-pass
        self.command_n = 0.0
        self.f_z: float | None = None  # filtered body-z specific force (from the first sample)
        self._t: float | None = None
        self._since: float | None = None
        self.state: LandDetected | None = None  # before the first sample

    def on_command(self, control: ControlInput) -> None:
        self.command_n = float(sum(control.rotor_thrust_n))

    def update(self, imu: ImuSample, vehicle: VehicleState, descending: bool) -> LandDetected:
        """The stages after this sample: a new LandDetected when one changes, else the one before
        (its t is when the stages it says began; the commander node publishes each new one)."""
        t = imu.t
        dt = 0.0 if self._t is None else max(t - self._t, 0.0)
        self._t = t
        a = self.airframe
        if self.thrust_n is None:
            self.thrust_n = self.thrust_f_n = self.command_n
            self.f_z = imu.accel_m_s2[2]
        self.thrust_n += (self.command_n - self.thrust_n) * min(1.0, dt / a.motor_time_constant_s)
        smoothing = min(1.0, dt / ACCEL_FILTER_S)
        self.thrust_f_n += (self.thrust_n - self.thrust_f_n) * smoothing
        self.f_z += (imu.accel_m_s2[2] - self.f_z) * smoothing
        # vertical acceleration in the world: R f - g, with the filtered body-z force (level enough here)
        w, x, y, _ = vehicle.quaternion
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        accel_up = self.f_z * cos_tilt - GRAVITY
        supported = (descending and vehicle.velocity[2] < VERTICAL_SPEED_MAX_M_S
                     and abs(accel_up) < VERTICAL_ACCEL_MAX_M_S2
                     and self.f_z - self.thrust_f_n / a.mass_kg > GROUND_MISMATCH_M_S2)
        contact = supported and abs(vehicle.velocity[2]) < VERTICAL_SPEED_MAX_M_S
        # the rotation only once in contact: a norm (numpy's, as ever) every step would be for nothing
        maybe = (contact and self.thrust_n < LOW_THRUST_FRACTION * a.hover_thrust_n
                 and float(np.linalg.norm(vehicle.angular_velocity)) < ROTATION_MAX_RAD_S)
        if not maybe:
            self._since = None
        elif self._since is None:
            self._since = t
        landed = maybe and t - self._since >= DWELL_S
        s = self.state
        if s is None or (supported, contact, maybe, landed) != (s.supported, s.ground_contact, s.maybe_landed, s.landed):
            self.state = LandDetected(t, supported, contact, maybe, landed)
        return self.state
