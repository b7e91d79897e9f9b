"""The simulator's sensor models: profiles, noise statistics, latency, faults, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.vehicle.sensors import DEFAULT_PROFILE, PROFILES, Fault, SensorSuite, pressure_hpa

RATE = 400.0
FIELD = np.array([0.015, 0.21, -0.43])


def run(profile: str, seconds: float, seed: int = 0, faults=(), position=lambda t: np.zeros(3)):
    suite = SensorSuite(PROFILES[profile], np.random.default_rng(seed), RATE, tuple(faults))
    out = []
    for k in range(round(seconds * RATE)):
        t = k / RATE
        p = position(t)
        out.append((t, suite.sample(k, t, np.array([0.0, 0.0, 9.81]), np.zeros(3), FIELD, 488.0 + p[2],
                                    p, np.zeros(3), 0.0)))
    return suite, out


def test_every_profile_documents_its_figures_and_source():
    assert set(PROFILES) == {"ideal", "mocap", "rtk", "gps"} and DEFAULT_PROFILE == "rtk"
    for p in PROFILES.values():
        assert p.description and p.source
        if p.gnss.enabled:
            assert 5.0 <= p.gnss.rate_hz <= 10.0
        if p.vision.enabled:
            assert 30.0 <= p.vision.rate_hz <= 100.0
    assert PROFILES["rtk"].gnss.eph_m <= 0.02 and 0.5 <= PROFILES["gps"].gnss.eph_m <= 2.0
    assert PROFILES["mocap"].vision.noise_m <= 0.01 and not PROFILES["mocap"].gnss.enabled


def test_ideal_is_exact():
    _, out = run("ideal", 1.0)
    accel = np.array([o.accel for _, o in out])
    np.testing.assert_array_equal(accel, np.tile([0.0, 0.0, 9.81], (len(out), 1)))
    fixes = [f for _, o in out for f in o.gnss]
    assert len(fixes) == 10 and all(np.all(f.position == 0.0) for f in fixes)
    assert all(o.baro_hpa is None or o.baro_hpa == pytest.approx(pressure_hpa(488.0)) for _, o in out)


def test_imu_noise_matches_the_density_and_the_turn_on_bias_is_constant_offset():
    suite, out = run("rtk", 10.0)
    gyro = np.array([o.gyro for _, o in out])
    imu = PROFILES["rtk"].imu
    sigma = imu.gyro_noise_density * math.sqrt(RATE)
    assert np.std(gyro, axis=0) == pytest.approx([sigma] * 3, rel=0.05)
    # the mean is the bias (turn-on plus a little random walk), well away from zero for 0.5 deg/s
    np.testing.assert_allclose(np.mean(gyro, axis=0), suite.gyro_bias, atol=4 * sigma / math.sqrt(len(gyro)) + 1e-4)


def test_rates_and_latency_of_gnss_and_mocap():
    _, out = run("rtk", 2.0)
    fixes = [(t, f) for t, o in out for f in o.gnss]
    assert len(fixes) == 20  # 10 Hz: those of t = 0 .. 1.9 s, the last arriving at 1.95 s
    assert all(t - f.t_valid == pytest.approx(PROFILES["rtk"].gnss.latency_s) for t, f in fixes)
    _, out = run("mocap", 1.0)
    vis = [(t, v) for t, o in out for v in o.vision]
    assert len(vis) == 99 and all(t - v.t_valid == pytest.approx(0.01) for t, v in vis)
    assert not any(o.gnss for _, o in out)
    mags = [o.mag for _, o in out if o.mag is not None]
    baros = [o.baro_hpa for _, o in out if o.baro_hpa is not None]
    assert len(mags) == 100 and len(baros) == 50


def test_gps_error_wanders_slowly_at_the_metre_level():
    errs = []
    for seed in range(16):
        _, out = run("gps", 8.0, seed=seed)
        errs.append(np.array([f.position for _, o in out for f in o.gnss]))
    e = np.concatenate(errs)
    assert 0.6 < np.std(e[:, 0]) < 1.6 and np.std(e[:, 2]) > np.std(e[:, 0])
    # correlated: consecutive fixes differ by about the white part (0.2 m), far less than the error
    steps = np.concatenate([np.diff(x[:, 0]) for x in errs])
    assert np.std(steps) < 0.4 < np.std(e[:, 0])


def test_same_seed_same_readings_other_seed_other_readings():
    _, a = run("gps", 3.0, seed=4)
    _, b = run("gps", 3.0, seed=4)
    _, c = run("gps", 3.0, seed=5)
    flat = lambda out: np.concatenate([np.concatenate([o.accel, o.gyro] + [f.position for f in o.gnss])
                                       for _, o in out])
    np.testing.assert_array_equal(flat(a), flat(b))
    assert not np.array_equal(flat(a), flat(c))


@pytest.mark.parametrize("text, kind, start, duration, value", [
    ("gnss_dropout@30:5", "gnss_dropout", 30.0, 5.0, None),
    ("gnss_bias@20:10=3,0,0", "gnss_bias", 20.0, 10.0, (3.0, 0.0, 0.0)),
    ("baro_stuck@15", "baro_stuck", 15.0, math.inf, None),
    ("baro_bias@1:2=4", "baro_bias", 1.0, 2.0, 4.0),
])
def test_fault_specs_parse_and_print_back(text, kind, start, duration, value):
    f = Fault.parse(text)
    assert (f.kind, f.start_s, f.duration_s, f.value) == (kind, start, duration, value)
    assert Fault.parse(f.spec) == f


@pytest.mark.parametrize("text", ["gnss_nap@3", "gnss_dropout", "gnss_dropout@x", "gnss_dropout@3:0",
                                  "gnss_dropout@3=1", "gnss_bias@3=1,2"])
def test_bad_fault_specs_say_what_is_wrong(text):
    with pytest.raises(ValueError, match="KIND@START"):
        Fault.parse(text)


def test_gnss_faults_drop_freeze_and_bias_the_fixes():
    moving = lambda t: np.array([t, 0.0, 0.0])
    _, out = run("ideal", 4.0, faults=[Fault.parse("gnss_dropout@1:1"), Fault.parse("gnss_stuck@2:1"),
                                       Fault.parse("gnss_bias@3:1=0,5,0")], position=moving)
    fixes = [f for _, o in out for f in o.gnss]
    t = np.array([f.t_valid for f in fixes])
    assert not np.any((t >= 1.0) & (t < 2.0))  # dropout
    stuck = [f for f in fixes if 2.0 <= f.t_valid < 3.0]
    assert len(stuck) == 10 and all(f.position[0] == pytest.approx(0.9) for f in stuck)
    biased = [f for f in fixes if 3.0 <= f.t_valid < 4.0]
    assert all(f.position[1] == pytest.approx(5.0) and f.position[0] == pytest.approx(f.t_valid) for f in biased)


def test_baro_faults():
    _, out = run("ideal", 2.0, faults=[Fault.parse("baro_bias@0.5:0.5=10"), Fault.parse("baro_stuck@1.5")],
                 position=lambda t: np.array([0.0, 0.0, t]))
    baro = [(t, o.baro_hpa) for t, o in out if o.baro_hpa is not None]
    biased = [p for t, p in baro if 0.5 <= t < 1.0]
    assert all(p == pytest.approx(pressure_hpa(488.0 + t + 10.0), abs=0.01) for (t, _), p in
               zip([b for b in baro if 0.5 <= b[0] < 1.0], biased))
    stuck = {p for t, p in baro if t >= 1.5}
    assert len(stuck) == 1


def test_normals_drawn_ahead_are_the_draws_one_at_a_time():
    """sitl/vehicle/normals.py hands out blocks drawn ahead: the same numbers, in the same order, as
    the models' own small draws from the Generator (a buffer refilled across a request included)."""
    from sitl.vehicle.normals import Normals

    normals, direct = Normals(np.random.default_rng(9), block=7), np.random.default_rng(9)
    for n in (12, 3, 1, 5, 9, 1, 1, 4, 12, 20):
        got = [normals.one()] if n == 1 else normals.take(n)
        want = [float(direct.standard_normal())] if n == 1 else direct.standard_normal(n).tolist()
        assert got == want


@pytest.mark.parametrize("profile", ["rtk", "mocap"])
def test_the_attitude_is_read_only_at_the_steps_reads_attitude_names(profile):
    """The simulator works out the body-frame field and the yaw only where reads_attitude() says
    sample() reads them: elsewhere it passes nothing, and every magnetometer and external-position
    reading still comes from the field and yaw given."""
    suite = SensorSuite(PROFILES[profile], np.random.default_rng(2), RATE)
    mags = vision = 0
    for k in range(400):
        reads = suite.reads_attitude(k)
        out = suite.sample(k, k / RATE, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0), FIELD if reads else None, 488.0,
                           np.zeros(3), np.zeros(3), 0.3 if reads else math.nan)
        assert (out.mag is not None) <= reads
        if out.mag is not None:
            mags += 1
            np.testing.assert_allclose(out.mag, FIELD, atol=0.03)
        for v in out.vision:
            vision += 1
            assert v.yaw == pytest.approx(0.3, abs=0.05)
    assert mags == 100 and vision == (99 if profile == "mocap" else 0)


def test_a_tilted_touchdown_is_read_by_the_gyro_that_turned_it():
    """Ground contact levels a vehicle that lands tilted within one step and leaves no rate behind
    (dynamics.py): the simulator's gyro reads the rate that turned it that step, so an estimator
    integrating the gyro ends level with the truth (it used to keep the landing tilt, read gravity as
    acceleration and reject every fix after touchdown). Other steps read the state's rate."""
    from autopilot.geometry import quat_mul_floats, tilt_of
    from autopilot.mavlink.link import mavlink
    from sitl.vehicle import dynamics
    from sitl.vehicle.sim import Simulator, SimConfig

    sim = Simulator(SimConfig(link="udp:127.0.0.1:9", sensors="ideal", world="ideal", turbulence="none"))
    try:
        roll = math.radians(6.0)
        x = sim.x
        x[dynamics.POS] = (0.0, 0.0, 0.004)
        x[dynamics.VEL] = (0.0, 0.3, -0.5)
        x[dynamics.QUAT] = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
        x[dynamics.OMEGA] = (0.0, 0.0, 0.0)
        gyros, q, sent = [], [], []
        for _ in range(3):
            q.append(tuple(x[dynamics.QUAT].tolist()))
            sim._step()
            gyros.append(sim._gyro_override)
            hil = sim._make_messages()[-1][1]  # HIL_SENSOR, the step's last message
            cls = mavlink.MAVLink_hil_sensor_message
            sent.append(cls.unpacker.unpack(hil + bytes(cls.unpacker.size - len(hil)))[4:7])  # gyro, FRD
        q.append(tuple(x[dynamics.QUAT].tolist()))
        assert x[2] == 0.0 and tilt_of(np.array(q[-1])) < 1e-12  # on the ground, levelled
        touchdown = next(i for i, g in enumerate(gyros) if g is not None)
        assert all(g is None for i, g in enumerate(gyros) if i != touchdown)  # resting: the state's rate (0)
        wx, wy, wz = gyros[touchdown]
        dt = sim.dynamics.dt
        a = math.sqrt(wx * wx + wy * wy + wz * wz) * dt  # the step's rotation, integrated as an EKF does
        turn = (math.cos(a / 2), *(math.sin(a / 2) * w * dt / a for w in (wx, wy, wz)))
        assert np.allclose(quat_mul_floats(q[touchdown], turn), q[touchdown + 1], atol=1e-12)
        assert wx == pytest.approx(-roll / dt, rel=0.05)  # about 6 degrees back in one step
        # what HIL_SENSOR carries (ideal sensors: the rate itself, FRD): the turn, then rest
        assert sent[touchdown] == pytest.approx((wx, -wy, -wz), rel=1e-6)
        assert all(s == (0.0, 0.0, 0.0) for i, s in enumerate(sent) if i > touchdown)
    finally:
        sim.link.close()
