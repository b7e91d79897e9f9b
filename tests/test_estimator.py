"""The error-state EKF and its node, on synthetic sensor data (no simulator, no sockets)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.bus import Bus
from autopilot.commander import DENIED, Commander
from autopilot.estimation.ekf import EkfConfig, ErrorStateEkf
from autopilot.estimation.node import EstimatorNode
from autopilot.failure_injection import FailureInjector
from autopilot.geometry import DEFAULT_HOME, LocalProjection, enu_to_ned, quat_mul, quat_to_rot
from autopilot.magnetic_field import field_ned_gauss
from autopilot.msgs import BaroSample, GnssFix, ImuSample, MagSample

G = 9.81
FIELD_ENU = enu_to_ned(field_ned_gauss(*DEFAULT_HOME))  # gauss, the simulator's field at home (WMM)
RATE = 400.0
DT = 1.0 / RATE


def quat_from_euler(roll, pitch, yaw):
    def axis(angle, i):
        q = np.zeros(4)
        q[0], q[1 + i] = math.cos(angle / 2), math.sin(angle / 2)
        return q
    return quat_mul(axis(yaw, 2), quat_mul(axis(pitch, 1), axis(roll, 0)))


def attitude_error_deg(q_a, q_b) -> float:
    return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q_a, q_b))))))


class Flight:
    """A kinematic truth: a horizontal circle (radius r, period T) at height h with a steady yaw rate,
    level; the IMU reads R^T (a - g) + bias + noise, the rest as the simulator's profiles do."""

    def __init__(self, seed=0, radius=0.0, period=20.0, height=0.0, yaw_rate=0.0, accel_bias=(0, 0, 0),
                 gyro_bias=(0, 0, 0), imu_noise=True, gnss_std=(0.01, 0.015), gnss_latency=0.05):
        self.rng = np.random.default_rng(seed)
        self.r, self.w, self.h, self.yaw_rate = radius, 2 * math.pi / period, height, yaw_rate
        self.ba, self.bg = np.array(accel_bias, float), np.array(gyro_bias, float)
        self.imu_noise = imu_noise
        self.gnss_std, self.gnss_latency = gnss_std, gnss_latency
        self.projection = LocalProjection(*DEFAULT_HOME)

    def truth(self, t):
        r, w = self.r, self.w
        p = np.array([r * math.sin(w * t), r * (1 - math.cos(w * t)), self.h])
        v = np.array([r * w * math.cos(w * t), r * w * math.sin(w * t), 0.0])
        a = np.array([-r * w * w * math.sin(w * t), r * w * w * math.cos(w * t), 0.0])
        q = quat_from_euler(0.0, 0.0, 0.3 + self.yaw_rate * t)
        return p, v, a, q

    def imu(self, t) -> ImuSample:
        p, v, a, q = self.truth(t)
        R = quat_to_rot(q)
        f = R.T @ (a + np.array([0, 0, G])) + self.ba
        w = np.array([0.0, 0.0, self.yaw_rate]) + self.bg
        if self.imu_noise:
            f = f + self.rng.standard_normal(3) * 0.004 * math.sqrt(RATE)
            w = w + self.rng.standard_normal(3) * 3.4e-4 * math.sqrt(RATE)
        return ImuSample(t, tuple(f), tuple(w))

    def mag(self, t) -> MagSample:
        q = self.truth(t)[3]
        return MagSample(t, tuple(quat_to_rot(q).T @ FIELD_ENU + self.rng.standard_normal(3) * 0.004))

    def baro(self, t) -> BaroSample:
        z = self.truth(t)[0][2] + 1.3 + self.rng.standard_normal() * 0.1
        return BaroSample(t, 950.0, DEFAULT_HOME[2] + z)

    def gnss(self, t_valid) -> GnssFix:
        p, v, _, _ = self.truth(t_valid)
        h, vert = self.gnss_std
        p = p + self.rng.standard_normal(3) * np.array([h, h, vert])
        v = v + self.rng.standard_normal(3) * 0.03
        lat, lon, alt = self.projection.to_global(p)
        return GnssFix(t_valid, lat, lon, alt, tuple(v), 6, h, vert)

    def fly(self, bus: Bus, t_end: float, t_start: float = 0.0, gnss=lambda t: True, gnss_offset=None,
            gnss_fault=lambda fix: fix):
        """Publish every sample from t_start to t_end, as main.py does (others first, IMU last)."""
        n0, n1 = round(t_start * RATE), round(t_end * RATE)
        for k in range(n0, n1):
            t = k * DT
            if k % 40 == 0 and gnss(t) and t >= self.gnss_latency:
                fix = self.gnss(t - self.gnss_latency)
                if gnss_offset is not None:
                    lat, lon, alt = self.projection.to_global(self.projection.to_enu(fix.lat_deg, fix.lon_deg,
                                                                                     fix.alt_m) + gnss_offset)
                    fix = GnssFix(fix.t, lat, lon, alt, fix.velocity, fix.fix_type, fix.eph_m, fix.epv_m)
                bus.publish("/sensors/gnss", gnss_fault(fix))
            if k % 4 == 0:
                bus.publish("/sensors/mag", self.mag(t))
            if k % 8 == 0:
                bus.publish("/sensors/baro", self.baro(t))
            bus.publish("/sensors/imu", self.imu(t))


def make_node(flight: Flight):
    bus = Bus()
    seen: dict[str, list] = {}
    bus.subscribe_all(lambda topic, msg: seen.setdefault(topic, []).append(msg))
    return bus, EstimatorNode(bus, flight.projection), seen


def test_initial_attitude_from_the_mean_specific_force_and_field():
    ekf = ErrorStateEkf()
    q = quat_from_euler(math.radians(5), math.radians(-8), math.radians(130))
    R = quat_to_rot(q)
    ekf.initialise(0.0, R.T @ np.array([0, 0, G]), R.T @ FIELD_ENU, np.zeros(3), (0.01, 0.01), 0.0)
    assert attitude_error_deg(ekf.q, q) < 1e-6


def test_hover_converges_and_estimates_the_gyro_bias():
    bias = (0.004, -0.006, 0.008)  # rad/s, about the simulator's 0.5 deg/s turn-on sigma
    flight = Flight(height=0.0, gyro_bias=bias)
    bus, node, seen = make_node(flight)
    flight.fly(bus, 30.0)
    e = node.ekf
    np.testing.assert_allclose(e.bg, bias, atol=4e-4)
    p, v, _, q = flight.truth(e.t)
    assert np.linalg.norm(e.p - p) < 0.02 and np.linalg.norm(e.v - v) < 0.03
    assert attitude_error_deg(e.q, q) < 0.2
    assert node.arm_check() is None
    assert not seen.get("/estimator/rejected")
    assert any("converged" in ev.text for ev in seen["/events"])
    status = seen["/estimator/status"][-1]
    assert status.converged and len(status.covariance_diagonal) == 16


def test_turning_flight_separates_accelerometer_bias_from_tilt():
    bias = (0.05, -0.04, 0.03)
    flight = Flight(radius=3.0, period=15.0, height=2.0, yaw_rate=0.4, accel_bias=bias)
    bus, node, _ = make_node(flight)
    flight.fly(bus, 45.0)
    e = node.ekf
    np.testing.assert_allclose(e.ba, bias, atol=0.01)
    assert attitude_error_deg(e.q, flight.truth(e.t)[3]) < 0.2


def test_before_initialisation_and_while_settling_arming_is_refused():
    flight = Flight()
    bus, node, _ = make_node(flight)
    assert "not initialised" in node.arm_check()
    flight.fly(bus, 0.5)
    assert node.initialised and node.arm_check() is not None  # settling
    flight.fly(bus, 6.0, t_start=0.5)
    assert node.arm_check() is None



def test_the_arm_check_asked_every_turn_follows_every_sample():
    """arm_check's answer is kept between IMU samples (the loop asks every turn): asked after every
    sample, and twice, it says what a node asked only now and then says, from "not initialised"
    through settling and convergence to None."""
    flight = Flight()
    bus = Bus()
    asked, seldom = EstimatorNode(bus, flight.projection), EstimatorNode(bus, flight.projection)
    answers = []
    samples = []
    bus.subscribe("/sensors/imu", lambda _t, imu: samples.append(imu))
    for k in range(round(6.0 * RATE)):
        flight.fly(bus, (k + 1) * DT, t_start=k * DT)
        answer = asked.arm_check()
        assert asked.arm_check() == answer
        if k % 37 == 0:
            assert seldom.arm_check() == answer, samples[-1].t
        answers.append(answer)
    kinds = [a if a is None else a.split(" (")[0] for a in answers]
    assert kinds[0] == "estimator not initialised" and kinds[-1] is None
    assert "estimator settling" in kinds
    first_ready = kinds.index(None)
    assert all(a is None for a in kinds[first_ready:])


def test_commander_denies_arming_with_the_checks_reason():
    commander = Commander(LocalProjection(*DEFAULT_HOME))
    flight = Flight()
    p, v, _, q = flight.truth(0.0)
    from autopilot.msgs import VehicleState
    commander.update(0.0, VehicleState(0.0, tuple(p), tuple(v), tuple(q), (0.0, 0.0, 0.0)))
    commander.arm_check = lambda: "estimator not converged (yaw uncertainty 5.00 deg > 3)"
    assert commander.arm() == DENIED and not commander.armed
    assert commander.drain_notices()[-1].text == "Arming denied: estimator not converged (yaw uncertainty 5.00 deg > 3)"
    commander.arm_check = lambda: None
    assert commander.arm() != DENIED and commander.armed


def test_an_outlier_fix_is_rejected_logged_and_leaves_the_estimate_alone():
    flight = Flight(radius=2.0, height=2.0)
    bus, node, seen = make_node(flight)
    flight.fly(bus, 10.0)
    before = node.ekf.p.copy()
    flight.fly(bus, 10.25, t_start=10.0, gnss_offset=np.array([8.0, 0.0, 0.0]))  # fixes 8 m east, 0.25 s
    rejected = seen["/estimator/rejected"]
    assert rejected and {r.sensor for r in rejected} == {"gnss_pos"}
    assert all(r.test_ratio > 1 and not r.accepted for r in rejected)
    assert np.linalg.norm(node.ekf.p - flight.truth(node.ekf.t)[0]) < 0.05
    assert np.linalg.norm(node.ekf.p - before) < 1.0  # moved with the vehicle, not 8 m
    assert any("gnss_pos rejected" in ev.text for ev in seen["/events"])
    flight.fly(bus, 11.0, t_start=10.25)
    assert any("gnss_pos accepted again" in ev.text for ev in seen["/events"])


def test_a_fix_rejected_for_a_second_resets_the_position_to_it():
    flight = Flight(height=2.0)
    bus, node, seen = make_node(flight)
    flight.fly(bus, 8.0)
    offset = np.array([6.0, 0.0, 0.0])
    flight.fly(bus, 10.0, t_start=8.0, gnss_offset=offset)
    assert np.linalg.norm(node.ekf.p - (flight.truth(node.ekf.t)[0] + offset)) < 0.1
    assert any("position reset to gnss_pos" in ev.text for ev in seen["/events"])


def test_gnss_garbage_is_never_believed_the_filter_dead_reckons():
    """FAILURE_TYPE_GARBAGE as failure_injection.py makes it: random fixes fail the quality check or the
    gate and never agree with each other, so no run of rejections resets the state to them."""
    flight = Flight(height=2.0)
    bus, node, seen = make_node(flight)
    flight.fly(bus, 8.0)
    injector = FailureInjector(bus, {"SYS_FAILURE_EN": 1})
    assert injector.inject(mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_GARBAGE, 0) == \
        mavlink.MAV_RESULT_ACCEPTED
    flight.fly(bus, 14.0, t_start=8.0, gnss_fault=lambda fix: injector.sensor("/sensors/gnss", fix))
    texts = [ev.text for ev in seen["/events"]]
    assert not [t for t in texts if "reset to" in t], texts
    assert any("GNSS quality check failed" in t for t in texts) and any("dead reckoning" in t for t in texts)
    e = node.ekf
    p, v, _, _ = flight.truth(e.t)
    assert np.linalg.norm(e.p[:2] - p[:2]) < 0.5 and abs(e.p[2] - p[2]) < 0.2 and np.linalg.norm(e.v - v) < 0.2


def test_dead_reckoning_through_a_5_s_dropout_and_recovery_after_it():
    flight = Flight(radius=2.0, period=20.0, height=2.0)
    bus, node, seen = make_node(flight)
    flight.fly(bus, 40.0, gnss=lambda t: not 20.0 <= t < 25.0)
    texts = [ev.text for ev in seen["/events"]]
    assert any("dead reckoning" in t for t in texts) and any("position fixes back" in t for t in texts)
    states = seen["/estimator/state"]
    t = np.array([s.t for s in states])
    err = np.array([np.linalg.norm(np.array(s.position) - flight.truth(s.t)[0]) for s in states])
    assert err[(t > 20) & (t < 25.2)].max() < 0.5  # inertial only for 5 s
    assert err[(t > 27.0)].max() < 0.05  # back to RTK accuracy within 2 s
    assert not seen.get("/estimator/rejected")  # the grown uncertainty let the fixes back in


def test_heading_only_magnetometer_fusion_also_works():
    flight = Flight(gyro_bias=(0.0, 0.0, 0.006))
    bus = Bus()
    node = EstimatorNode(bus, flight.projection, EkfConfig(mag_fusion="heading"))
    flight.fly(bus, 30.0)
    assert abs(node.ekf.bg[2] - 0.006) < 5e-4
    assert attitude_error_deg(node.ekf.q, flight.truth(node.ekf.t)[3]) < 0.3


@pytest.mark.benchmark
def test_propagation_is_cheap_enough_for_400_hz_in_python():
    ekf = ErrorStateEkf()
    ekf.initialise(0.0, (0, 0, G), tuple(FIELD_ENU), np.zeros(3), (0.01, 0.01), 0.0)
    f = np.array((0.01, -0.02, G))
    n = 4000
    start = time.perf_counter()
    for _ in range(n):
        ekf.predict(f, (0.001, 0.0, 0.0), DT)
    per_call_us = (time.perf_counter() - start) / n * 1e6
    print(f"ErrorStateEkf.predict: {per_call_us:.1f} us per call (400 Hz needs well under 2500)")
    assert per_call_us < 150, per_call_us  # ~2.5 us of CPU (compiled), ~20 us as numpy


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_measurement_is_rejected(bad):
    ekf = ErrorStateEkf()
    ekf.initialise(0.0, (0, 0, G), tuple(FIELD_ENU), np.zeros(3), (0.01, 0.01), 0.0)
    res = ekf.fuse_position(0.0, (bad, 0.0, 0.0), (0.01, 0.01, 0.01), 5.0)
    assert not res.accepted and np.all(np.isfinite(ekf.p))
