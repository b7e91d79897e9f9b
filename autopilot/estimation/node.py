"""The estimator node: feeds the error-state EKF (ekf.py) from the bus and publishes what it knows.

Subscribes `/sensors/imu`, `/sensors/mag`, `/sensors/baro`, `/sensors/gnss`, `/sensors/vision`, and
`/vehicle/land_detected` and `/mission/current` (the flight phase): landing near the ground the vertical velocity gets
extra process noise (touchdown_velocity_noise), and while the ground carries the vehicle (touchdown, as the land detector
sees it from thrust and specific force, not from this estimate) zero vertical velocity is fused, as
PX4's EKF2 does at rest. An accelerometer that misses the touchdown impulse (instantaneous specific
force, as Gazebo's and RotorPy's) would otherwise leave the filter sinking at the descent speed,
rejecting the position fixes that disagree.
The IMU is the clock: main.py publishes a step's other samples first, then its IMU sample, on which
the node propagates (400 Hz, trapezoidal average of the last two samples), fuses what arrived in
time order, and publishes `/estimator/state` (contract). Measurements whose time of validity is in
the past (GNSS, external position) are fused against the state at that time (ekf.py).

Published besides the state: `/estimator/innovation/<sensor>` for every update (innovation, its
variance, the test ratio, accepted or not), `/estimator/rejected` for each refused measurement,
`/estimator/status` at STATUS_RATE_HZ (covariance diagonal, biases, standard deviations, converged,
dead reckoning). Notable changes (a sensor rejected and accepted again, a reset, GNSS lost and
regained, convergence) are published as `/events` (the GCS link sends them on as STATUSTEXT).

Start: the filter initialises after INIT_S of samples at rest (mean specific force for the level,
mean field for the heading) once a position source has been heard; height starts from a precise fix
(RTK, motion capture), otherwise at 0: the vehicle boots on the ground at home, and the barometer
(with its offset estimated) holds the height from there, as PX4's ekf2 does with its origin; the
height of such an imprecise fix is then not fused at all (PX4's EKF2_HGT_REF = baro).

GNSS quality (PX4's EKF2_GPS_CHECK, on what HIL_GPS carries): a fix is used only with a 3D fix, finite
values and its reported accuracy within EKF2_REQ_EPH / EKF2_REQ_EPV; a receiver that fails this
(a broken one, FAILURE_TYPE_GARBAGE) is not fused at all, said once on /events.

Dead reckoning: without position fixes the filter runs on the IMU, barometer and magnetometer, its
position uncertainty growing, so fixes that return pass the gate. A position (velocity) source
rejected for RESET_AFTER_S in a row resets the state to it (PX4 does the same after its no-aiding
timeout), but only if its fixes have agreed with each other for as long (`_Consistency`): positions
that move as their velocities say, velocities that change no faster than a vehicle can. Random fixes
never reset the filter; the vehicle dead-reckons and the position-loss failsafe acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import magnetic_field
from autopilot.estimation.ekf import ErrorStateEkf, EkfConfig, Fusion
from autopilot.geometry import LocalProjection
from autopilot.msgs import (BaroSample, EstimatorStatus, Event, ExternalPosition, GnssFix, ImuSample, Innovation,
                            MagSample, VehicleState)

SENSORS = ("gnss_pos", "gnss_vel", "vision_pos", "baro", "mag", "rest_vz")
INNOVATION_TOPICS = {sensor: f"/estimator/innovation/{sensor}" for sensor in SENSORS}
STATUS_RATE_HZ = 10.0
INIT_S = 0.25  # of IMU samples averaged for the initial attitude
RESET_AFTER_S = 1.0  # a position/velocity source rejected this long in a row: reset to it
AIDING_LOST_S = 0.5  # no position fix for this long: dead reckoning
PRECISE_HEIGHT_M = 0.3  # a fix whose vertical accuracy is better starts the height
GNSS_EPH_MAX_M = 3.0  # PX4's EKF2_REQ_EPH
GNSS_EPV_MAX_M = 5.0  # PX4's EKF2_REQ_EPV
CONSISTENT_SIGMAS = 5.0  # two successive fixes agree within this many of their combined standard deviations
ACCEL_MAX_M_S2 = 20.0  # between two velocity fixes: faster than this, no multicopter changes speed
CONSISTENCY_GAP_S = 0.5  # fixes further apart than this do not continue a run of agreeing ones
GNSS_PASS_S = 1.0  # a receiver that failed the quality check is used again once it has passed this long
SPEED_MAX_M_S = 30.0  # between two position (height) fixes without velocity: external vision, baro
TOUCHDOWN_ZONE_M = 1.0  # height below which a landing expects the ground


@dataclass(frozen=True)
class ConvergenceCheck:
    """Pre-arm thresholds on the filter's standard deviations (PX4 checks its innovations likewise)."""

    settle_s: float = 1.0  # after initialisation
    position_h_m: float = 1.0
    position_v_m: float = 0.5
    velocity_m_s: float = 0.3
    tilt_deg: float = 1.0
    yaw_deg: float = 3.0
    gyro_bias_deg_s: float = 0.5  # roll and pitch axes: half the initial uncertainty, being learnt
    quiet_s: float = 1.0  # no rejected measurement for this long


class _Consistency:
    """How long a source's rejected fixes have agreed with each other (the condition for a reset to them)."""

    def __init__(self):
        self.since = math.nan
        self._last: tuple[float, np.ndarray, np.ndarray | None, np.ndarray] | None = None

    def agreed_for(self, t: float, value: np.ndarray, std: np.ndarray, rate: np.ndarray | None,
                   rate_max: float) -> float:
        """Add a fix (value with per-axis std, and its rate of change if known, else at most rate_max);
        return for how long the run of successive agreeing fixes has lasted."""
        last, self._last = self._last, (t, value, rate, std)
        if last is None or not 0.0 < t - last[0] <= CONSISTENCY_GAP_S:
            self.since = t
            return 0.0
        t0, v0, r0, s0 = last
        dt = t - t0
        step = value - v0
        if rate is not None and r0 is not None:
            step = step - 0.5 * (rate + r0) * dt
            slack = 0.0
        else:
            slack = rate_max * dt
        bound = CONSISTENT_SIGMAS * np.sqrt(np.square(std) + np.square(s0)) + slack
        if not np.all(np.abs(step) <= bound):
            self.since = t
        return t - self.since

    def clear(self) -> None:
        self._last = None


class EstimatorNode:
    def __init__(self, bus, projection: LocalProjection, config: EkfConfig = EkfConfig(),
                 check: ConvergenceCheck = ConvergenceCheck()):
        self.bus = bus
        self.projection = projection
        self.ekf = ErrorStateEkf(config)
        self.config = config
        self.check = check
        self.initialised = False
        self.t_init = math.nan
        self._now = 0.0  # time of the IMU sample being processed: what an event is stamped with
        self._queue: list[tuple[float, int, str, object]] = []
        self._seq = 0
        self._last_imu: ImuSample | None = None
        self._init_accel: list = []
        self._init_mag: list = []
        self._init_baro: float | None = None
        self._init_fix: tuple[np.ndarray, tuple[float, float]] | None = None
        self._t0 = math.nan  # first IMU sample
        self._rejecting_since: dict[str, float] = {}
        self._consistency = {sensor: _Consistency() for sensor in ("gnss_pos", "gnss_vel", "vision_pos", "baro")}
        self._gnss_failed_t = -math.inf  # the last fix that failed the quality check
        self._gnss_usable_said = True
        self._last_reject_t = -math.inf
        self._last_aiding_t = -math.inf
        self._aiding_lost = False
        self._next_status_t = 0.0
        self._converged_said = False
        self.state: VehicleState | None = None
        self._supported = False
        self._landing = False
        # arm_check's answer, kept from one IMU sample to the next (only _on_imu changes what it depends
        # on): the loop asks every turn (loop.GroundHold), the commander at 400 Hz until converged
        self._arm: tuple[str | None] | None = None
        self._updating = False
        self._fuse = {"mag": self._fuse_mag, "baro": self._fuse_baro, "gnss": self._fuse_gnss, "vision": self._fuse_vision}
        for topic, kind in (("/sensors/mag", "mag"), ("/sensors/baro", "baro"), ("/sensors/gnss", "gnss"),
                            ("/sensors/vision", "vision")):
            bus.subscribe(topic, lambda _t, msg, kind=kind: self._enqueue(kind, msg))
        bus.subscribe("/sensors/imu", lambda _t, msg: self._on_imu(msg))
        bus.subscribe("/vehicle/land_detected", lambda _t, msg: setattr(self, "_supported", msg.supported))
        # the flight phase, not the commander state: a mission's final landing is state "mission", phase "land"
        bus.subscribe("/mission/current", lambda _t, msg: setattr(self, "_landing", msg.state == "land"))

    # -- queries --------------------------------------------------------------------------------
    def arm_check(self) -> str | None:
        """None when the estimate is good enough to fly on, else why not (for the pre-arm check)."""
        if self._arm is not None:
            return self._arm[0]
        reason = self._arm_reason()
        if not self._updating:  # mid-update the answer may still change
            self._arm = (reason,)
        return reason

    def _arm_reason(self) -> str | None:
        if not self.initialised:
            return "estimator not initialised (waiting for a position fix)"
        c, t = self.check, self.ekf.t
        if t - self.t_init < c.settle_s:
            return "estimator settling"
        sd = self.ekf.std().tolist()  # floats: max() over numpy scalars costs several times more
        limits = (("horizontal position", max(sd[0], sd[1]), c.position_h_m, "m"),
                  ("vertical position", sd[2], c.position_v_m, "m"),
                  ("velocity", max(sd[3:6]), c.velocity_m_s, "m/s"),
                  ("tilt", math.degrees(max(sd[6], sd[7])), c.tilt_deg, "deg"),
                  ("yaw", math.degrees(sd[8]), c.yaw_deg, "deg"),
                  ("gyro bias", math.degrees(max(sd[12:14])), c.gyro_bias_deg_s, "deg/s"))
        for name, value, limit, unit in limits:
            if value > limit:
                return f"estimator not converged ({name} uncertainty {value:.2f} {unit} > {limit:g})"
        if t - self._last_reject_t < c.quiet_s:
            return "estimator innovations failing"
        if self._aiding_lost:
            return "estimator has no position fix"
        return None

    # -- input ----------------------------------------------------------------------------------
    def _enqueue(self, kind: str, msg) -> None:
        self._seq += 1
        self._queue.append((msg.t, self._seq, kind, msg))

    def _on_imu(self, imu: ImuSample) -> None:
        self._arm, self._updating = None, True
        try:
            self._update(imu)
        finally:
            self._updating = False

    def _update(self, imu: ImuSample) -> None:
        self._now = imu.t
        if not self.initialised:
            self._gather(imu)
            return
        prev = self._last_imu
        dt = imu.t - prev.t
        if dt > 0:
            a0, a1, g0, g1 = prev.accel_m_s2, imu.accel_m_s2, prev.gyro_rad_s, imu.gyro_rad_s
            f = ((a0[0] + a1[0]) * 0.5, (a0[1] + a1[1]) * 0.5, (a0[2] + a1[2]) * 0.5)
            w = ((g0[0] + g1[0]) * 0.5, (g0[1] + g1[1]) * 0.5, (g0[2] + g1[2]) * 0.5)
            self.ekf.predict(f, w, dt)
            if self._landing and self.ekf.p[2] < TOUCHDOWN_ZONE_M:
                # Touchdown is an impulse the accelerometer may miss (instantaneous specific force):
                # vertical velocity is held loosely near the ground, so position fixes correct it.
                self.ekf.P[5, 5] += self.config.touchdown_velocity_noise ** 2 * dt
        self._last_imu = imu
        if self._queue:
            self._queue.sort()  # by (t, seq): the seqs differ, so the rest is never compared
            queue, self._queue = self._queue, []
            fuse = self._fuse
            for _t, _s, kind, msg in queue:
                fuse[kind](msg)
        if self._supported:
            self._fuse_at_rest()
        self._supervise(imu.t)
        self._publish(imu)

    def _gather(self, imu: ImuSample) -> None:
        """Before initialisation: average the IMU and mag, keep the latest baro and fix."""
        for _t, _s, kind, msg in self._queue:
            if kind == "mag":
                self._init_mag.append(msg.field_gauss)
            elif kind == "baro":
                self._init_baro = msg.altitude_m - self.projection.alt_m
            elif kind == "gnss" and msg.fix_type >= 3:
                pos = self.projection.to_enu(msg.lat_deg, msg.lon_deg, msg.alt_m)
                self._init_fix = (pos, (_finite(msg.eph_m, 1.0), _finite(msg.epv_m, 1.0)))
            elif kind == "vision":
                self._init_fix = (np.array(msg.position), (_finite(msg.std_m[0], 0.05), _finite(msg.std_m[2], 0.05)))
        self._queue = []
        self._init_accel.append(imu.accel_m_s2)
        self._last_imu = imu
        if not math.isfinite(self._t0):
            self._t0 = imu.t
        enough = imu.t - self._t0 >= INIT_S
        if not (enough and self._init_mag and self._init_fix is not None):
            return
        pos, (h, v) = self._init_fix
        pos = pos.copy()
        if v > PRECISE_HEIGHT_M:
            pos[2], v = 0.0, self.config.init_pos_v
        home = self.projection
        self.ekf.set_magnetic_field(*magnetic_field.declination_inclination_deg(home.lat_deg, home.lon_deg, home.alt_m))
        self.ekf.initialise(imu.t, np.mean(self._init_accel, axis=0), np.mean(self._init_mag, axis=0),
                            pos, (h, v), self._init_baro)
        self.initialised, self.t_init = True, imu.t
        self._last_aiding_t = imu.t
        self._say("info", "EKF initialised: level from the accelerometer, heading from the magnetometer")

    # -- fusion ---------------------------------------------------------------------------------
    def _fuse_gnss(self, fix: GnssFix) -> None:
        if fix.fix_type < 3:
            return
        if not self._gnss_usable(fix):
            return
        c = self.config
        pos = self.projection.to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m)
        vel = np.array(fix.velocity, dtype=float)
        h, v = max(_finite(fix.eph_m, 2.0), c.gnss_pos_min), max(_finite(fix.epv_m, 3.0), c.gnss_pos_min)
        # Height from a standard receiver is not fused: its error wanders (metres, over a minute), and
        # fused as white noise it would drag the baro-held height with it. RTK heights are fused.
        axes = (0, 1, 2) if v <= PRECISE_HEIGHT_M else (0, 1)
        self._position_fix("gnss_pos", fix.t, pos, np.array([h, h, v]), c.gnss_pos_gate, axes, vel)
        std = np.full(3, c.gnss_vel_noise)
        res = self.ekf.fuse_velocity(fix.t, vel, std, c.gnss_vel_gate)
        if self._record("gnss_vel", fix.t, res) and self._may_reset("gnss_vel", fix.t, vel, std, None, ACCEL_MAX_M_S2):
            self.ekf.reset_velocity(vel, std)
            self._reset_said("gnss_vel", "velocity")

    def _gnss_usable(self, fix: GnssFix) -> bool:
        """PX4's GNSS quality check: finite values, accuracy reported within EKF2_REQ_EPH/EPV (NaN: none
        reported); after a failure, passed for GNSS_PASS_S before the fixes are used again."""
        values = (fix.lat_deg, fix.lon_deg, fix.alt_m, *fix.velocity)
        eph, epv = _finite(fix.eph_m, 0.0), _finite(fix.epv_m, 0.0)
        why = ("non-finite fix" if not all(math.isfinite(x) for x in values)
               else f"eph {eph:.2f} m" if not 0.0 <= eph <= GNSS_EPH_MAX_M
               else f"epv {epv:.2f} m" if not 0.0 <= epv <= GNSS_EPV_MAX_M else None)
        if why is not None:
            self._gnss_failed_t = fix.t
            for sensor in ("gnss_pos", "gnss_vel"):  # a reset needs an unbroken run of good fixes
                self._consistency[sensor].clear()
            if self._gnss_usable_said:
                self._gnss_usable_said = False
                self._say("warning", f"EKF: GNSS quality check failed ({why}): not fused")
            return False
        if fix.t - self._gnss_failed_t < GNSS_PASS_S:
            return False
        if not self._gnss_usable_said:
            self._gnss_usable_said = True
            self._say("info", f"EKF: GNSS quality check passed for {GNSS_PASS_S:g} s: fused again")
        return True

    def _fuse_vision(self, ext: ExternalPosition) -> None:
        c = self.config
        std = np.array([max(_finite(s, 0.05), c.vision_pos_min) for s in ext.std_m])
        self._position_fix("vision_pos", ext.t, np.array(ext.position), std, c.vision_gate)

    def _position_fix(self, sensor: str, t: float, pos: np.ndarray, std: np.ndarray, gate: float,
                      axes=(0, 1, 2), vel: np.ndarray | None = None) -> None:
        res = self.ekf.fuse_position(t, pos, std, gate, axes)
        rejected = self._record(sensor, t, res)
        if not rejected:
            self._aiding(t)
        elif self._may_reset(sensor, t, pos[list(axes)], std[list(axes)],
                             None if vel is None else vel[list(axes)], SPEED_MAX_M_S):
            if len(axes) < 3:
                pos, std = np.append(pos[:2], self.ekf.p[2]), np.append(std[:2], self.ekf.std()[2])
            self.ekf.reset_position(pos, std)
            self._reset_said(sensor, "position")
            self._aiding(t)

    def _fuse_at_rest(self) -> None:
        c = self.config
        res = self.ekf.fuse_vertical_velocity(0.0, c.rest_velocity_noise, c.rest_gate)
        if self._record("rest_vz", self.ekf.t, res):  # still sinking at the descent speed: trust the ground
            self.ekf.reset_vertical_velocity(0.0, c.rest_velocity_noise)

    def _fuse_baro(self, baro: BaroSample) -> None:
        c = self.config
        height = baro.altitude_m - self.projection.alt_m
        res = self.ekf.fuse_baro(height, c.baro_noise, c.baro_gate)
        if self._record("baro", baro.t, res) and self._may_reset("baro", baro.t, np.array([height]),
                                                                 np.array([c.baro_noise]), None, SPEED_MAX_M_S):
            self.ekf.bb = height - self.ekf.p[2]  # the baro jumped: take its new offset
            self._reset_said("baro", "baro offset")

    def _fuse_mag(self, mag: MagSample) -> None:
        c = self.config
        if c.mag_fusion == "heading":
            res = self.ekf.fuse_mag_heading(mag.field_gauss, c.mag_heading_noise, c.mag_gate)
        else:
            res = self.ekf.fuse_mag_direction(mag.field_gauss, c.mag_direction_noise, c.mag_gate)
        self._record("mag", mag.t, res)

    def _record(self, sensor: str, t: float, res: Fusion) -> bool:
        """Publish the update; track runs of rejections; True if this one was rejected."""
        msg = Innovation(t, sensor, tuple(res.innovation.tolist()), tuple(res.variance.tolist()),  # float64: the same floats
                         float(res.test_ratio), res.accepted)
        self.bus.publish(INNOVATION_TOPICS[sensor], msg)
        if res.accepted:
            if sensor in self._consistency:
                self._consistency[sensor].clear()
            since = self._rejecting_since.pop(sensor, None)
            if since is not None:
                self._say("info", f"EKF: {sensor} accepted again after {t - since:.1f} s")
            return False
        self.bus.publish("/estimator/rejected", msg)
        self._last_reject_t = self.ekf.t
        if sensor not in self._rejecting_since:
            self._rejecting_since[sensor] = t
            self._say("warning", f"EKF: {sensor} rejected (test ratio {res.test_ratio:.1f})")
        return True

    def _may_reset(self, sensor: str, t: float, value: np.ndarray, std: np.ndarray, rate: np.ndarray | None,
                   rate_max: float) -> bool:
        """A rejected fix: reset to it once the source has been rejected, and self-consistent, for RESET_AFTER_S."""
        agreed = self._consistency[sensor].agreed_for(t, value, std, rate, rate_max)
        return min(agreed, t - self._rejecting_since.get(sensor, t)) >= RESET_AFTER_S

    def _reset_said(self, sensor: str, what: str) -> None:
        since = self._rejecting_since.pop(sensor)
        self._say("warning", f"EKF: {what} reset to {sensor} after {self.ekf.t - since:.1f} s of rejections")

    def _aiding(self, t: float) -> None:
        if self._aiding_lost:
            self._say("info", f"EKF: position fixes back after {self.ekf.t - self._last_aiding_t:.1f} s")
            self._aiding_lost = False
        self._last_aiding_t = max(self._last_aiding_t, t)

    def _supervise(self, t: float) -> None:
        if not self._aiding_lost and t - self._last_aiding_t > AIDING_LOST_S:
            self._aiding_lost = True
            self._say("warning", f"EKF: no position fix for {AIDING_LOST_S:g} s: dead reckoning")
        if not self._converged_said and self.arm_check() is None:
            self._converged_said = True
            self._say("info", f"EKF converged {t - self.t_init:.1f} s after initialisation")

    # -- output ---------------------------------------------------------------------------------
    def _publish(self, imu: ImuSample) -> None:
        e = self.ekf
        g, x = imu.gyro_rad_s, e.nominal()
        self.state = VehicleState(imu.t, (x[0], x[1], x[2]), (x[3], x[4], x[5]), (x[6], x[7], x[8], x[9]),
                                  (g[0] - x[13], g[1] - x[14], g[2] - x[15]))
        self.bus.publish("/estimator/state", self.state)
        if imu.t + 1e-9 >= self._next_status_t:
            self._next_status_t = imu.t + 1.0 / STATUS_RATE_HZ
            sd = e.std()
            self.bus.publish("/estimator/status", EstimatorStatus(
                imu.t, self.arm_check() is None, self._aiding_lost, tuple(np.diag(e.P).tolist()),
                tuple(sd[0:3].tolist()), tuple(sd[3:6].tolist()), tuple(np.degrees(sd[6:9]).tolist()),
                tuple(e.ba.tolist()), tuple(e.bg.tolist()), float(e.bb), float(imu.t - self._last_aiding_t)))

    def _say(self, level: str, text: str) -> None:
        self.bus.publish("/events", Event(self._now, level, text))


def _finite(x: float, default: float) -> float:
    return x if x is not None and math.isfinite(x) else default
