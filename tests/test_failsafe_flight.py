"""Failsafes in real SITL flights, triggered by real clients, their actions read back from the MCAP log.

MAVSDK (geofence, failure and param plugins): an inclusion polygon uploaded, a goto beyond it: the
vehicle holds before the fence (the predicted trajectory crosses it first) and never leaves it; then
GPS off (failure injection, SYS_FAILURE_EN 1): dead reckoning, LAND once the position is invalid
(EKF2_NOAID_TOUT) for COM_POS_FS_DELAY, touchdown.
Re-armed, a motor stopped: LAND at once (FD_ACT_MOT_TOUT).
pymavlink (our ground station): a small pack (BAT1_CAPACITY) and a rally point: low battery warns,
critical returns (COM_LOW_BAT_ACT 1) to the rally point, nearer than home, and lands there;
the emergency level then keeps the return (RTL is COM_LOW_BAT_ACT 1's action for it). And a takeoff
above GF_MAX_VER_DIST with GF_ACTION 5: LAND before the vehicle reaches the ceiling.
GPS garbage (pymavlink MAV_CMD_INJECT_FAILURE) in a hover: the EKF never believes it, dead-reckons,
and the position-loss failsafe lands the vehicle under control. LAND sent mid-climb: the land
detector never infers ground contact in the air.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging.reader import read_log
from autopilot.mavlink.ports import ports
from autopilot.mission import MissionItem
from sitl.ground.mission_client import upload_mission
from sitl.ground.station import GroundStation, mavutil
from sitl.vehicle.sensors import MEMS_IMU
from sitl_process import against_sitl

mavsdk = pytest.importorskip("mavsdk", minversion="4.0")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.failure import FailureAsync, FailureType, FailureUnit  # noqa: E402
from mavsdk.asyncio.plugins.geofence import (Circle, FenceType, GeofenceAsync, GeofenceData, Point,  # noqa: E402
                                             Polygon)
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from test_mavsdk import autopilot, until  # noqa: E402

pytestmark = pytest.mark.sitl
mav = mavutil.mavlink
PROJ = LocalProjection(*DEFAULT_HOME)
ALT = 2.0
FENCE_EAST_M = 3.0  # the inclusion square: east -3..3, north -3..3
GOTO_EAST_M = 6.0
RALLY_EN = (-2.0, 1.5)


def flown(tmp_path, first_instance: int, script, topics: list[str]):
    """Run `script(port)` (a ground station on the API port) against a running `quadpilot sitl`; the
    flight's log, read back (`topics` only). The SITL output is printed if the script fails."""
    instance, _ = against_sitl(tmp_path, first_instance, lambda instance: script(ports(instance).api))
    return read_log(tmp_path / f"sitl-{instance}.mcap", topics)


def geo(east: float, north: float) -> tuple[float, float]:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return lat, lon


async def take_off(action, telemetry) -> None:
    await until(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok, 60, "armable")
    await action.arm()
    await action.takeoff()
    await until(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > ALT - 0.2, 60, "the takeoff altitude")


async def fence_gps_and_motor(port: int) -> None:
    async with autopilot(port) as system:
        telemetry, action, param = TelemetryAsync(system), ActionAsync(system), ParamAsync(system)
        geofence = GeofenceAsync(system)
        await param.set_param_int("SYS_FAILURE_EN", 1)
        failure = FailureAsync(system)  # the plugin reads SYS_FAILURE_EN once, when it starts
        await action.set_takeoff_altitude(ALT)
        s = FENCE_EAST_M
        square = [Point(*geo(e, n)) for e, n in [(-s, -s), (s, -s), (s, s), (-s, s)]]
        await geofence.upload_geofence(GeofenceData(
            [Polygon(square, FenceType.INCLUSION)], [Circle(Point(*geo(-2.0, -2.0)), 0.5, FenceType.EXCLUSION)]))
        await take_off(action, telemetry)
        home = await telemetry.home()
        await action.goto_location(*geo(GOTO_EAST_M, 0.0), home.absolute_altitude_m + ALT, 90.0)
        await until(telemetry.subscribe_status_text(), lambda st: st.text.startswith("Geofence: breach ahead"), 60,
                    "the geofence failsafe")
        await until(telemetry.subscribe_velocity_ned(),  # held: stopped before the fence
                    lambda v: math.hypot(v.north_m_s, v.east_m_s) < 0.02, 30, "the vehicle held")
        await asyncio.sleep(1.0)
        await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
        await until(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 30, "LAND after GPS loss")
        await until(telemetry.subscribe_armed(), lambda a: not a, 120, "disarmed after landing")
        await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
        await asyncio.sleep(3.0)
        await take_off(action, telemetry)
        await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
        await until(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 10, "LAND after a motor failure")


def events(log) -> list[tuple[float, str]]:
    return list(zip(log.array("/events", "t"), log.array("/events", "text")))


def first(log, words: str) -> float:
    return next(t for t, text in events(log) if words in text)


def mode_at(log, t: float) -> str:
    ts, modes = log.array("/vehicle/status", "t"), log.array("/vehicle/status", "mode")
    return modes[np.searchsorted(ts, t, side="right") - 1]


def test_mavsdk_geofence_holds_before_the_fence_gps_loss_lands_motor_failure_lands(tmp_path):
    log = flown(tmp_path, 160, lambda port: asyncio.run(asyncio.wait_for(fence_gps_and_motor(port), 400)),
                ["/vehicle/truth", "/vehicle/status", "/events"])
    t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    said = [text for _, text in events(log)]
    assert "Geofence accepted: 5 items" in said and "Failure injected: gps off" in said
    # the fence: acted on ahead of the breach (HOLD), and the vehicle stayed inside it
    breach = first(log, "Geofence: breach ahead")
    assert "failsafe HOLD" in next(text for text in said if text.startswith("Geofence:"))
    gps_off = first(log, "Failure injected: gps off")
    flight = (t > breach - 5.0) & (t < gps_off)
    assert p[flight, 0].max() < FENCE_EAST_M, p[flight, 0].max()
    assert mode_at(log, breach + 0.1) == "HOLD"
    held = (t > gps_off - 0.5) & (t < gps_off)
    assert np.ptp(p[held, 0]) < 0.2 and p[held, 0].max() > FENCE_EAST_M - 1.5  # stopped near the fence, inside
    # GPS off: dead reckoning from 0.5 s, invalid after EKF2_NOAID_TOUT (5 s), LAND COM_POS_FS_DELAY (1 s) later
    lost = first(log, "Position lost")
    assert 6.4 < lost - gps_off < 7.0, lost - gps_off
    assert mode_at(log, lost + 0.1) == "LAND"
    down = first(log, "Landed: disarmed")
    assert down > lost and p[np.searchsorted(t, down), 2] < 0.05
    # the motor: LAND within FD_ACT_MOT_TOUT (0.1 s) and a control tick
    motor = first(log, "Failure injected: motor 1 off")
    detected = first(log, "Motor 1 failure detected")
    assert 0.09 < detected - motor < 0.15 and mode_at(log, detected + 0.05) == "LAND"


def battery_and_rally(port: int) -> dict:
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    station.wait_heartbeat(120)
    station.wait_armable(60)
    for name, value in (("BAT1_CAPACITY", CAPACITY_MAH), ("BAT_LOW_THR", 0.5), ("BAT_CRIT_THR", 0.25),
                        ("COM_LOW_BAT_ACT", 1), ("MIS_TAKEOFF_ALT", ALT)):
        station.param_set(name, value)
    lat, lon = geo(*RALLY_EN)
    rally = [MissionItem(0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_RALLY_POINT,
                         x=round(lat * 1e7), y=round(lon * 1e7), z=ALT)]
    upload_mission(station.conn, rally, mission_type=mav.MAV_MISSION_TYPE_RALLY)
    station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    station.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, ALT)
    while -station.local_position()[2] < ALT - 0.2:
        pass
    lat, lon = geo(*GOTO_EN)  # nearer the rally point than home
    station.command_int(mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 0, 0, math.nan,
                        x=round(lat * 1e7), y=round(lon * 1e7), z=ALT)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:  # until it has landed by itself
        hb = station.recv("HEARTBEAT", timeout=1.0)
        if hb is not None and hb.get_srcComponent() == 1 and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            break
    else:
        raise AssertionError("still armed 300 s after takeoff")


CAPACITY_MAH = 40.0  # 2131 J: ~16 s of hover at ~135 W
GOTO_EN = (-3.0, 2.5)


def test_pymavlink_battery_failsafe_returns_to_the_rally_point_and_lands(tmp_path):
    log = flown(tmp_path, 170, battery_and_rally, ["/vehicle/truth", "/vehicle/status", "/events", "/power"])
    t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    low, critical = first(log, "Low battery level"), first(log, "Critical battery level")
    assert low < critical
    capacity_j = CAPACITY_MAH * 1e-3 * 14.8 * 3600.0
    energy_t, energy = log.array("/power", "t"), log.array("/power", "energy_j")
    used = np.interp(critical, energy_t, energy) / capacity_j
    assert 0.75 <= used < 0.76, used  # BAT_CRIT_THR 0.25: acted on at the control tick it was crossed
    assert mode_at(log, critical + 0.1) == "RTL"
    assert first(log, "Return to rally point 0") >= critical
    assert "Emergency battery level: 5 % remaining: RTL kept" in [text for _, text in events(log)]
    assert np.linalg.norm(p[np.searchsorted(t, critical), :2] - GOTO_EN) < 0.5  # it was at the goto target
    down = first(log, "Landed: disarmed")
    end = p[np.searchsorted(t, down)]
    assert np.linalg.norm(end[:2] - RALLY_EN) < 0.3 and end[2] < 0.05, end


CEILING_M = 3.0


def takeoff_through_the_ceiling(port: int) -> None:
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    station.wait_heartbeat(120)
    station.wait_armable(60)
    station.param_set("GF_MAX_VER_DIST", CEILING_M)
    station.param_set("GF_ACTION", 5)  # land
    station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    station.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 5.0)
    deadline = time.monotonic() + 200
    while time.monotonic() < deadline:  # until it has landed by itself
        hb = station.recv("HEARTBEAT", timeout=1.0)
        if hb is not None and hb.get_srcComponent() == 1 and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            return
    raise AssertionError("still armed 200 s after takeoff")


def test_pymavlink_ceiling_lands_before_gf_max_ver_dist(tmp_path):
    log = flown(tmp_path, 175, takeoff_through_the_ceiling, ["/vehicle/truth", "/vehicle/status", "/events"])
    t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    breach = first(log, "Geofence: breach ahead, above GF_MAX_VER_DIST 3 m: failsafe LAND")
    assert mode_at(log, breach + 0.1) == "LAND"
    assert 1.5 < p[:, 2].max() < CEILING_M, p[:, 2].max()  # turned down before the ceiling
    down = first(log, "Landed: disarmed")
    assert p[np.searchsorted(t, down), 2] < 0.05


def wait_disarmed(station: GroundStation, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        hb = station.recv("HEARTBEAT", timeout=1.0)
        if hb is not None and hb.get_srcComponent() == 1 and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            return
    raise AssertionError(f"still armed {timeout_s:.0f} s after takeoff")


def take_off_to(station: GroundStation, altitude_m: float, reached_m: float) -> None:
    station.wait_heartbeat(120)
    station.wait_armable(60)
    station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    station.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, altitude_m)
    while -station.local_position()[2] < reached_m:
        pass


def gps_garbage_in_a_hover(port: int) -> None:
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    station.wait_heartbeat(120)
    station.param_set("SYS_FAILURE_EN", 1)
    take_off_to(station, ALT, ALT - 0.05)
    boot_ms = station.wait_for("LOCAL_POSITION_NED", 3.0).time_boot_ms
    while station.wait_for("LOCAL_POSITION_NED", 3.0).time_boot_ms < boot_ms + 2000:  # 2 s of hover
        pass
    station.command(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_TYPE_GARBAGE, 0)
    wait_disarmed(station, 200)


def test_pymavlink_gps_garbage_is_never_believed_position_loss_lands(tmp_path):
    log = flown(tmp_path, 180, gps_garbage_in_a_hover, ["/vehicle/truth", "/vehicle/status", "/events"])
    t, p, v = (log.array("/vehicle/truth", k) for k in ("t", "position", "velocity"))
    garbage = first(log, "Failure injected: gps garbage")
    after = [text for ts, text in events(log) if ts >= garbage]
    assert not [text for text in after if "reset to gnss" in text], after  # never believed
    assert "EKF: GNSS quality check failed" in " ".join(after)
    lost = first(log, "Position lost")
    assert 6.4 < lost - garbage < 7.0, lost - garbage  # dead reckoning from 0.5 s, EKF2_NOAID_TOUT 5 s, COM_POS_FS_DELAY 1 s
    assert mode_at(log, lost + 0.1) == "LAND"
    down = first(log, "Landed: disarmed")
    flight = (t >= garbage) & (t <= down)
    assert v[flight, 2].min() > -1.0, v[flight, 2].min()  # descended under control, never fell
    start = p[np.searchsorted(t, garbage), :2]
    drift = np.linalg.norm(p[flight, :2] - start, axis=1).max()
    # Dead reckoning holds the vehicle near where GPS went bad. In a hover the accelerometer's turn-on
    # bias cannot be told from tilt, so the vehicle drifts as 0.5 b t^2 with b up to sqrt(2) x 3 sigma
    # of the 2 mg per axis (1.1-2.0 m by touchdown in runs here: when the failure lands, in wall time,
    # varies with the load); a garbage fix believed would move it kilometres.
    bound = 0.5 * math.sqrt(2.0) * 3.0 * MEMS_IMU.accel_turn_on * (down - garbage) ** 2
    assert drift < bound, (drift, bound)
    assert p[np.searchsorted(t, down), 2] < 0.05


def land_mid_climb(port: int) -> None:
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    take_off_to(station, 5.0, 2.0)  # still climbing
    station.command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, 0)
    wait_disarmed(station, 200)


def test_pymavlink_land_mid_climb_no_ground_contact_in_the_air(tmp_path):
    log = flown(tmp_path, 185, land_mid_climb, ["/vehicle/truth", "/vehicle/status", "/events",
                                                         "/vehicle/land_detected"])
    t, p, v = (log.array("/vehicle/truth", k) for k in ("t", "position", "velocity"))
    land = next(ts for ts, mode in zip(log.array("/vehicle/status", "t"), log.array("/vehicle/status", "mode"))
                if mode == "LAND")
    assert v[np.searchsorted(t, land), 2] > 0.3  # LAND began during the climb
    # /vehicle/land_detected is published on change: each truth sample under the state last published
    latest = np.searchsorted(log.array("/vehicle/land_detected", "t"), t, side="right") - 1
    for flag in ("supported", "ground_contact", "maybe_landed"):
        on = np.asarray(log.array("/vehicle/land_detected", flag), dtype=bool)[latest] & (latest >= 0)
        assert on.any() and p[on, 2].max() < 0.2, (flag, p[on, 2].max() if on.any() else None)
    said = [text for _, text in events(log)]
    assert not [text for text in said if "reset to" in text or "rest_vz rejected" in text], said
    down = first(log, "Landed: disarmed")
    assert p[np.searchsorted(t, down), 2] < 0.05
