"""MAVSDK (the real client: MAVSDK-Python 4, whose wheel carries the C++ core) against `quadpilot sitl`.

One flight, as a MAVSDK user flies it: discover the autopilot, wait for a healthy, armable vehicle,
set the takeoff altitude parameter, upload a mission built from MissionItems, arm, start from the
ground (the autopilot takes off first, as PX4 does), pause (HOLD) and resume, follow mission_progress
to the end while flight_mode reads MISSION, return to launch, land, disarm; then download the mission
and compare.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

import pytest

from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.mavlink.ports import ports
from sitl_process import against_sitl

mavsdk = pytest.importorskip("mavsdk", minversion="4.0")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.sitl
PROJ = LocalProjection(*DEFAULT_HOME)
ALT = 2.5


def waypoint(east: float, north: float) -> MissionItem:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT, speed_m_s=1.0,
                       is_fly_through=False, acceptance_radius_m=0.3)


async def until(aiter, predicate, timeout: float, what: str):
    async def first():
        async for value in aiter:
            if predicate(value):
                return value
    try:
        return await asyncio.wait_for(first(), timeout)
    except asyncio.TimeoutError:
        raise AssertionError(f"MAVSDK: {what} not seen within {timeout:.0f} s") from None


@contextlib.asynccontextmanager
async def autopilot(port: int, timeout_s: float = 120.0):
    """MAVSDK as a ground station listening on `port`: the first autopilot it discovers."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await sdk.first_autopilot(timeout_s=timeout_s)
        assert system is not None, "MAVSDK discovered no autopilot"
        yield system


async def recorded(modes: list, mode, timeout: float) -> None:
    """Wait until `mode` is the latest flight mode the recorder saw."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not (modes and modes[-1] == mode):
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"MAVSDK: flight mode {mode.name} not seen within {timeout:.0f} s: {modes}")
        await asyncio.sleep(0.02)


async def fly(port: int) -> dict:
    async with autopilot(port) as system:  # the first run compiles the NMPC
        telemetry, action, mission, param = (TelemetryAsync(system), ActionAsync(system),
                                             MissionAsync(system), ParamAsync(system))
        await until(telemetry.subscribe_health(),
                    lambda h: h.is_armable and h.is_global_position_ok and h.is_home_position_ok,
                    20, "a healthy, armable vehicle")
        home = await until(telemetry.subscribe_home(), lambda h: math.isfinite(h.latitude_deg), 10, "home")
        await action.set_takeoff_altitude(ALT)  # PARAM_SET MIS_TAKEOFF_ALT
        assert await param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(ALT)

        items = [waypoint(1.5, 0.0), waypoint(1.5, 1.5), waypoint(0.0, 1.5), waypoint(0.0, 0.5)]
        await mission.set_return_to_launch_after_mission(False)
        await mission.upload_mission(MissionPlan(items))

        modes: list[FlightMode] = []

        async def record_modes():
            async for mode in telemetry.subscribe_flight_mode():
                if not modes or modes[-1] != mode:
                    modes.append(mode)
        recorder = asyncio.ensure_future(record_modes())
        progress = []
        try:
            await action.arm()
            await mission.start_mission()
            # Pause after the first waypoint (HOLD), then resume: the mission goes on from item 1.
            await until(mission.subscribe_mission_progress(), lambda p: p.current >= 1, 60, "item 0 reached")
            await mission.pause_mission()
            await recorded(modes, FlightMode.HOLD, 10)
            await mission.start_mission()
            await recorded(modes, FlightMode.MISSION, 10)

            def done(p):
                progress.append((p.current, p.total))
                return p.total == len(items) and p.current == p.total
            await until(mission.subscribe_mission_progress(), done, 120, "mission progress to the end")
            assert await mission.is_mission_finished()
            mid_flight = list(modes)
            await action.return_to_launch()
            await until(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 10, "RTL mode")
            await until(telemetry.subscribe_in_air(), lambda a: not a, 120, "landed")
            await until(telemetry.subscribe_armed(), lambda a: not a, 20, "disarmed")
            position = await telemetry.position()
        finally:
            recorder.cancel()
        downloaded = (await mission.download_mission()).mission_items
        return {"items": items, "downloaded": downloaded, "modes": mid_flight, "progress": progress,
                "home": home, "position": position}


def test_mavsdk_flies_a_mission_from_the_ground_returns_and_lands(tmp_path):
    _, result = against_sitl(tmp_path, 30, lambda instance: asyncio.run(asyncio.wait_for(fly(ports(instance).api), 240)))

    modes = result["modes"]  # as heartbeats (1 Hz) reported them until progress reached the end
    if modes[-1] == FlightMode.HOLD:
        modes = modes[:-1]  # holding after the last item, as PX4 does, if a heartbeat told it already
    assert modes[-3:] == [FlightMode.MISSION, FlightMode.HOLD, FlightMode.MISSION], modes  # run, pause, resume
    currents = [c for c, _ in result["progress"]]
    assert currents == sorted(currents) and currents[-1] == 4, result["progress"]
    # Back on the ground at home (RTL), within a few decimetres.
    east, north, _ = PROJ.to_enu(result["position"].latitude_deg, result["position"].longitude_deg, DEFAULT_HOME[2])
    assert math.hypot(east, north) < 0.5, (east, north)
    assert result["position"].relative_altitude_m < 0.3
    assert result["home"].latitude_deg == pytest.approx(DEFAULT_HOME[0], abs=1e-6)

    up, down = result["items"], result["downloaded"]
    assert len(down) == len(up)
    for a, b in zip(up, down):
        assert b.latitude_deg == pytest.approx(a.latitude_deg, abs=1e-7)
        assert b.longitude_deg == pytest.approx(a.longitude_deg, abs=1e-7)
        assert b.relative_altitude_m == pytest.approx(a.relative_altitude_m, abs=1e-3)
        assert b.speed_m_s == pytest.approx(a.speed_m_s, abs=1e-3)
        assert b.acceptance_radius_m == pytest.approx(a.acceptance_radius_m, abs=1e-3)
