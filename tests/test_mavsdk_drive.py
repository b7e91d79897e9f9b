"""MAVSDK-Python 4 drives `quadpilot sitl --speed 1` the way PX4 SITL users do from a script: integer
parameters (PX4's bytewise encoding), home right after discovery, takeoff, goto_location
(DO_REPOSITION), do_orbit (DO_ORBIT), an offboard position box and a velocity leg, then land. Every
figure is read back from the flight's MCAP log: where the vehicle really flew, not what was ACKed.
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
from sitl_process import against_sitl

mavsdk = pytest.importorskip("mavsdk", minversion="4.0")
from mavsdk.asyncio.plugins.action import ActionAsync, OrbitYawBehavior  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from test_mavsdk import autopilot, until  # noqa: E402

pytestmark = pytest.mark.sitl
PROJ = LocalProjection(*DEFAULT_HOME)
ALT = 2.5
GOTO = (3.0, 0.0)  # east, north (m)
ORBIT_CENTRE, ORBIT_RADIUS, ORBIT_SPEED = (3.0, 2.0), 2.0, 1.0
BOX = [(1.0, 0.0), (1.0, 2.0), (-1.0, 2.0), (-1.0, 0.0)]  # (north, east) corners, m, offboard NED
VELOCITY_EAST = 1.0


async def near(telemetry, north: float, east: float, down: float, radius: float, timeout: float, what: str):
    def close(pv):
        p = pv.position
        return math.dist((p.north_m, p.east_m, p.down_m), (north, east, down)) < radius
    await until(telemetry.subscribe_position_velocity_ned(), close, timeout, what)


class Lap:
    """True once the vehicle has gone once round the orbit's centre on its circle (the wall clock
    says nothing about simulated time on a loaded machine)."""

    def __init__(self):
        self.angle, self.last = 0.0, None

    def __call__(self, pv) -> bool:
        e, n = pv.position.east_m - ORBIT_CENTRE[0], pv.position.north_m - ORBIT_CENTRE[1]
        if abs(math.hypot(e, n) - ORBIT_RADIUS) > 0.2:
            return False
        a = math.atan2(n, e)
        if self.last is not None:
            self.angle += (a - self.last + math.pi) % (2 * math.pi) - math.pi
        self.last = a
        return abs(self.angle) > 2 * math.pi


async def drive(port: int) -> dict:
    async with autopilot(port) as system:
        discovered = time.monotonic()
        telemetry, action, param, offboard = (TelemetryAsync(system), ActionAsync(system), ParamAsync(system),
                                              OffboardAsync(system))
        home = await telemetry.home()  # the cached value a script reads right after connecting
        while not math.isfinite(home.latitude_deg) and time.monotonic() - discovered < 5.0:
            await asyncio.sleep(0.05)
            home = await telemetry.home()
        home_after_s = time.monotonic() - discovered

        await param.set_param_int("NAV_DLL_ACT", 2)  # refused before: MAVSDK encodes integers bytewise
        dll = await param.get_param_int("NAV_DLL_ACT")
        await param.set_param_int("NAV_DLL_ACT", 0)
        await action.set_return_to_launch_altitude(4.0)  # RTL_RETURN_ALT
        rtl_alt = await action.get_return_to_launch_altitude()
        await action.set_takeoff_altitude(ALT)

        await until(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok, 90, "armable")
        await action.arm()
        await action.takeoff()
        await near(telemetry, 0.0, 0.0, -ALT, 0.3, 40, "takeoff altitude")

        lat, lon, _ = PROJ.to_global((*GOTO, 0.0))
        await action.goto_location(lat, lon, home.absolute_altitude_m + ALT, 90.0)
        await near(telemetry, GOTO[1], GOTO[0], -ALT, 0.2, 40, "the goto_location target")
        await asyncio.sleep(2.0)  # holding there

        lat, lon, _ = PROJ.to_global((*ORBIT_CENTRE, 0.0))
        await action.do_orbit(ORBIT_RADIUS, ORBIT_SPEED, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, lat, lon,
                              home.absolute_altitude_m + ALT)
        await until(telemetry.subscribe_position_velocity_ned(), Lap(), 90, "one lap of the orbit")

        await offboard.set_position_ned(PositionNedYaw(BOX[0][0], BOX[0][1], -ALT, 0.0))
        await offboard.start()
        for north, east in BOX + BOX[:1]:
            await offboard.set_position_ned(PositionNedYaw(north, east, -ALT, 0.0))
            await near(telemetry, north, east, -ALT, 0.15, 30, f"offboard corner {north, east}")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, VELOCITY_EAST, 0.0, 0.0))
        await until(telemetry.subscribe_position_velocity_ned(), lambda pv: pv.position.east_m > 3.5, 30,
                    "the velocity leg")  # 3.5 m east of the last corner
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.stop()
        await action.land()
        await until(telemetry.subscribe_in_air(), lambda a: not a, 60, "landed")
        return {"home": home, "home_after_s": home_after_s, "dll": dll, "rtl_alt": rtl_alt}


def windows(log, mode: str):
    """(start, end) sim times of each stretch /vehicle/status spent in `mode`."""
    t, modes = log.array("/vehicle/status", "t"), log.array("/vehicle/status", "mode")
    out, start = [], None
    for ti, mi in zip(t, modes):
        if mi == mode and start is None:
            start = ti
        elif mi != mode and start is not None:
            out.append((start, ti))
            start = None
    return out


def test_mavsdk_params_home_goto_orbit_and_offboard(tmp_path):
    instance, result = against_sitl(tmp_path, 140, lambda instance: asyncio.run(asyncio.wait_for(drive(ports(instance).api), 300)),
                                    speed="1")
    assert result["dll"] == 2 and result["rtl_alt"] == pytest.approx(4.0)
    assert result["home_after_s"] < 1.0 and result["home"].latitude_deg == pytest.approx(DEFAULT_HOME[0], abs=1e-6)

    log = read_log(tmp_path / f"sitl-{instance}.mcap", ["/vehicle/truth", "/vehicle/status"])
    t, p, v = (log.array("/vehicle/truth", k) for k in ("t", "position", "velocity"))

    def during(window, margin=0.0):
        return (t >= window[0] + margin) & (t <= window[1])

    # goto_location ends holding at its target (HOLD), within 10 cm
    hold = next(w for w in windows(log, "HOLD") if np.linalg.norm(p[during(w)][-1, :2] - GOTO) < 0.5)
    assert np.linalg.norm(p[during(hold)][-1] - (*GOTO, ALT)) < 0.1
    # the orbit: on the circle once round it (after the approach), at the asked speed
    orbit = windows(log, "ORBIT")[0]
    lap = during(orbit, margin=1.0)  # its approach: the goto ended on the circle
    radius = np.linalg.norm(p[lap, :2] - ORBIT_CENTRE, axis=1)
    speed = np.linalg.norm(v[lap, :2], axis=1)
    assert abs(np.median(radius) - ORBIT_RADIUS) < 0.1 and radius.max() - radius.min() < 0.4, radius
    assert abs(np.median(speed) - ORBIT_SPEED) < 0.1
    # offboard: each box corner reached within 15 cm, then the velocity leg flown at its speed
    off = windows(log, "OFFBOARD")[0]
    inside = during(off)
    for north, east in BOX:
        assert np.min(np.linalg.norm(p[inside] - (east, north, ALT), axis=1)) < 0.15, (north, east)
    # within 0.15 m/s: the default realistic world's light turbulence
    at_speed = inside & (np.abs(v[:, 0] - VELOCITY_EAST) < 0.15) & (np.abs(v[:, 1]) < 0.15)
    assert np.sum(np.diff(t, prepend=t[0])[at_speed]) > 2.5  # of the 3.5 s leg
