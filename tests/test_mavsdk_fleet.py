"""`quadpilot sitl --vehicles 3`: one MAVSDK-Python 4 script flies three vehicles at once, as with
PX4's multi-instance SITL (system ids 1..3, MAVSDK on 14540+i+k). Each flies a mission with a
MAVSDK loiter_time_s (sent as NAV_DELAY) and a camera action (accepted and logged with no camera
attached); each vehicle's own MCAP log shows it flew its own square and held at the loiter point.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging.reader import read_log
from autopilot.mavlink.ports import ports
from sitl_process import against_sitl

mavsdk = pytest.importorskip("mavsdk", minversion="4.0")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from test_mavsdk import until  # noqa: E402

pytestmark = pytest.mark.sitl
PROJ = LocalProjection(*DEFAULT_HOME)
VEHICLES, ALT, LOITER_S = 3, 2.0, 3.0


def square(size: float) -> list[tuple[float, float]]:
    return [(size, 0.0), (size, size), (0.0, size)]


def item(east, north, **kw) -> MissionItem:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT, speed_m_s=1.0,
                       is_fly_through=False, acceptance_radius_m=0.3, **kw)


async def fly_one(system, size: float) -> int:
    telemetry, action, mission = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
    await until(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok, 120, "armable")
    corners = square(size)
    items = [item(*corners[0], loiter_time_s=LOITER_S),
             item(*corners[1], camera_action=MissionItem.CameraAction.TAKE_PHOTO),
             item(*corners[2])]
    await mission.set_return_to_launch_after_mission(True)
    await mission.upload_mission(MissionPlan(items))
    await action.arm()
    await mission.start_mission()
    await until(telemetry.subscribe_in_air(), lambda a: a, 30, "in the air")
    await until(telemetry.subscribe_in_air(), lambda a: not a, 180, "landed")
    return await system.get_system_id()


async def fleet(first_port: int) -> list[int]:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        for k in range(VEHICLES):
            await sdk.add_any_connection(f"udpin://0.0.0.0:{first_port + k}")
        await sdk.first_autopilot(timeout_s=180.0)
        for _ in range(300):
            systems = [s for s in await sdk.get_systems() if await s.has_autopilot()]
            if len(systems) == VEHICLES:
                break
            await asyncio.sleep(0.2)
        ids = [await s.get_system_id() for s in systems]
        systems = [s for _, s in sorted(zip(ids, systems), key=lambda pair: pair[0])]
        assert sorted(ids) == [1, 2, 3], ids
        # vehicle k flies a square of k + 1 m, all at once
        return await asyncio.gather(*(fly_one(s, 1.0 + k) for k, s in enumerate(systems)))


def test_three_vehicles_fly_missions_with_a_loiter_and_a_camera_item_at_once(tmp_path):
    instance, ids = against_sitl(tmp_path, 146, lambda instance: asyncio.run(asyncio.wait_for(fleet(ports(instance).api), 420)),
                                 vehicles=VEHICLES)
    assert ids == [1, 2, 3]
    for k in range(VEHICLES):
        name = f"sitl-{instance}.mcap" if k == 0 else f"sitl-{instance}-{k + 1}.mcap"
        log = read_log(tmp_path / name, ["/vehicle/truth", "/events", "/mission/reached"])
        t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
        corners = np.array([(*c, ALT) for c in square(1.0 + k)])
        for c in corners:  # its own square, each corner within 15 cm
            assert np.min(np.linalg.norm(p - c, axis=1)) < 0.15, (k, c)
        # loiter_time_s: LOITER_S seconds within 10 cm of the first corner
        near = np.linalg.norm(p - corners[0], axis=1) < 0.1
        assert np.sum(np.diff(t, prepend=t[0])[near]) >= LOITER_S - 0.1, k
        texts = [e["text"] for e in log.topics["/events"]]
        assert any("IMAGE_START_CAPTURE: no camera attached" in x for x in texts), texts
        assert p[-1, 2] < 0.1 and math.hypot(*p[-1, :2]) < 0.3  # returned and landed at home
