"""The EKF's compiled predict and update (CasADi-generated C, autopilot/estimation/ekf.py) against the
same formulas written in numpy, on the same simulated IMU and fix sequence fed through two estimator
nodes: states, covariances and every fusion's outcome agree to floating-point noise. A formula changed
on one side only (a term dropped, the attitude taken after the step instead of before) fails here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.bus import Bus
from autopilot.estimation import ekf as ekf_module
from autopilot.estimation.ekf import N_ERR, XQ, EkfConfig, ErrorStateEkf, Fusion
from autopilot.estimation.node import EstimatorNode
from autopilot.geometry import quat_mul_floats, quat_to_rot
from autopilot.msgs import LandDetected
from test_estimator import Flight

RTOL = 1e-9


def _quat_exp(rx, ry, rz):
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-9:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def _normalised(q):
    n = math.sqrt(sum(c * c for c in q))
    w, x, y, z = (c / n for c in q)
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


class NumpyEkf(ErrorStateEkf):
    """The filter's predict and update as plain numpy (the formulas of ekf.py's docstring, as the
    filter computed them before they were generated to C), on the same state arrays."""

    def predict(self, accel, gyro, dt):
        c = self.config
        q = self.q
        R = quat_to_rot(q)
        f_w = R @ (np.asarray(accel, dtype=float) - self.ba)
        a = f_w + np.array([0.0, 0.0, -c.gravity])
        bg = self.bg
        q_next = _normalised(quat_mul_floats(q, _quat_exp(*((np.asarray(gyro) - bg) * dt))))
        F = np.eye(N_ERR)
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        fx, fy, fz = dt * f_w
        F[3:6, 6:9] = ((0.0, fz, -fy), (-fz, 0.0, fx), (fy, -fx, 0.0))  # -[dt f_w]x
        F[3:6, 9:12] = F[6:9, 12:15] = -dt * R
        density = np.array([0.0] * 3 + [c.accel_noise ** 2] * 3 + [c.gyro_noise ** 2] * 3
                           + [c.accel_bias_rw ** 2] * 3 + [c.gyro_bias_rw ** 2] * 3 + [c.baro_bias_rw ** 2])
        P = F @ self.P @ F.T + np.diag(density * dt)
        self.p[:] = self.p + self.v * dt + (0.5 * dt * dt) * a
        self.v[:] = self.v + a * dt
        self._x[XQ] = q_next
        self.P[:] = P
        self.t += dt
        self._record()

    def update(self, y, H, r_var, gate):
        y = np.atleast_1d(np.asarray(y, dtype=float))
        PHt = self.P @ H.T
        S = H @ PHt + np.diag(np.atleast_1d(r_var))
        s_diag = np.diag(S).copy()
        ratio = float(np.max(y * y / (gate * gate * s_diag)))
        if not ratio <= 1.0:
            return Fusion(y, s_diag, ratio, False)
        K = PHt @ np.linalg.inv(S)
        dx = K @ y
        P = self.P - K @ PHt.T
        self.P[:] = 0.5 * (P + P.T)
        self.p[:] += dx[0:3]
        self.v[:] += dx[3:6]
        self._hist_pv += dx[0:6]
        self._x[XQ] = _normalised(quat_mul_floats(_quat_exp(*dx[6:9]), self.q))
        self.ba[:] += dx[9:12]
        self.bg[:] += dx[12:15]
        self.bb += dx[15]
        return Fusion(y, s_diag, ratio, True)

    def fuse_mag_direction(self, field_body, std, gate):
        m = np.asarray(field_body, dtype=float)
        norm = math.sqrt(float(m @ m))
        if norm < 1e-6:
            return Fusion(np.zeros(3), np.full(3, math.inf), math.inf, False)
        Rt = self.R.T
        y = m / norm - Rt @ self.mag_ref
        mx, my, mz = self.mag_ref
        H = np.zeros((3, N_ERR))
        H[:, 6:9] = Rt @ np.array([[0.0, -mz, my], [mz, 0.0, -mx], [-my, mx, 0.0]])
        return self.update(y, H, np.full(3, std * std), gate)


class _Twins:
    """Two estimator nodes, each on its own bus, fed the same messages: the compiled filter and the numpy one."""

    def __init__(self, config: EkfConfig, projection):
        self.buses = (Bus(), Bus())
        self.compiled, self.reference = (EstimatorNode(bus, projection, config) for bus in self.buses)
        self.reference.ekf = NumpyEkf(config)
        self.fusions, self.events = ([], []), []
        for bus, out in zip(self.buses, self.fusions):
            bus.subscribe_all(lambda topic, msg, out=out: out.append(msg) if topic.startswith("/estimator/innov")
                              else None)
        self.buses[0].subscribe("/events", lambda _t, ev: self.events.append(ev))

    def publish(self, topic, msg):
        for bus in self.buses:
            bus.publish(topic, msg)


def _assert_same(a: ErrorStateEkf, b: ErrorStateEkf, where: str) -> None:
    scale = np.maximum(1.0, np.abs(b._x))
    assert np.all(np.abs(a._x - b._x) <= RTOL * scale), f"{where}: state {a._x - b._x}"
    d = np.sqrt(np.outer(np.diag(b.P), np.diag(b.P)))  # the covariance relative to its standard deviations
    err = np.abs(a.P - b.P) / d
    assert np.all(err <= RTOL), f"{where}: covariance off by {err.max():.3g} of sqrt(P_ii P_jj)"
    assert a.t == b.t and np.array_equal(a.P, a.P.T)


SCENARIOS = {
    # RTK: 3-row position fixes, delayed; a 6 m GNSS jump at 12 s is rejected, then reset to
    "rtk": (EkfConfig(), dict(radius=3.0, period=12.0, height=2.0, yaw_rate=0.3, accel_bias=(0.04, -0.03, 0.02),
                              gyro_bias=(0.003, -0.002, 0.004))),
    # standard GNSS (2-row horizontal fixes, height from the baro) and heading-only magnetometer
    "gps": (EkfConfig(mag_fusion="heading"), dict(radius=5.0, period=20.0, height=1.0, yaw_rate=-0.2,
                                                  gnss_std=(0.8, 1.5), gnss_latency=0.12)),
}


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_compiled_filter_matches_the_numpy_formulas(scenario):
    config, flight_args = SCENARIOS[scenario]
    flight = Flight(seed=3, **flight_args)
    twins = _Twins(config, flight.projection)
    compiled, reference = twins.compiled, twins.reference
    # at rest on the ground for 2 s (the zero vertical velocity is fused, 1 row), then flying
    twins.publish("/vehicle/land_detected", LandDetected(0.0, True, True, True, True))
    flight.fly(twins, 2.0)
    twins.publish("/vehicle/land_detected", LandDetected(2.0, False, False, False, False))
    for t0, t1, offset in ((2.0, 12.0, None), (12.0, 14.0, np.array([6.0, 0.0, 0.0])), (14.0, 16.0, None)):
        for k in range(round(t0 * 10), round(t1 * 10)):  # compare every 0.1 s
            flight.fly(twins, (k + 1) / 10, t_start=k / 10, gnss_offset=offset)
            assert compiled.initialised == reference.initialised
            if compiled.initialised:
                _assert_same(compiled.ekf, reference.ekf, f"t = {compiled.ekf.t:.4f}")
    a, b = twins.fusions
    assert len(a) == len(b) > 1000
    assert [(f.sensor, f.accepted) for f in a] == [(f.sensor, f.accepted) for f in b]
    assert sum(not f.accepted for f in a) > 5  # the jump was gated out before the reset
    assert any("position reset to gnss_pos" in ev.text for ev in twins.events)
    rows = {len(f.innovation) for f in a}
    assert rows == ({1, 3} if scenario == "rtk" else {1, 2, 3})
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fa.innovation, fb.innovation, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(fa.variance, fb.variance, rtol=RTOL)
        assert fa.test_ratio == pytest.approx(fb.test_ratio, rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("axis", [0, 2])
def test_a_non_finite_axis_rejects_the_whole_measurement(bad, axis):
    """C's fmax would drop a NaN test ratio and accept the fix; the generated max keeps it."""
    ekf = ErrorStateEkf()
    ekf.initialise(0.0, (0, 0, 9.81), (0.2, 0.1, -0.4), np.zeros(3), (0.01, 0.01), 0.0)
    x, P = ekf._x.copy(), ekf.P.copy()
    y = np.zeros(3)
    y[axis] = bad
    res = ekf.update(y, np.eye(3, N_ERR), np.full(3, 1e-4), 5.0)
    assert not res.accepted and not res.test_ratio <= 1.0
    assert np.array_equal(ekf._x, x) and np.array_equal(ekf.P, P)


def test_the_state_arrays_are_the_ones_the_library_is_bound_to():
    ekf = ErrorStateEkf()
    with pytest.raises(AttributeError):
        ekf.P = np.eye(N_ERR)  # a new array would not be seen by the compiled functions
    with pytest.raises(ValueError, match="1 to 3"):
        ekf.update(np.zeros(4), np.zeros((4, N_ERR)), np.ones(4), 5.0)


def test_the_library_is_cached_by_content(tmp_path):
    logs = []
    lib = ekf_module.library.__wrapped__(tmp_path, logs.append)
    assert any("generating C" in line for line in logs) and lib._name.endswith("ekf.so")
    logs.clear()
    assert ekf_module.library.__wrapped__(tmp_path, logs.append)._name == lib._name and logs == []
