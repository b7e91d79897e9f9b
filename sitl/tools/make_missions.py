"""Write the bundled missions: mission_files/*.{plan,waypoints} and their README.

    python -m sitl.tools.make_missions [--out mission_files]

The geometry is the paper's (García & Rosero, JAMRIS 2022), given in local ENU metres from home
(geometry.DEFAULT_HOME, PX4 SITL's Zurich home) and converted to lat/lon with LocalProjection:

- square:  2 m sides at 2 m height: (0,0,2) (2,0,2) (2,2,2) (0,2,2) (0,0,2), land at home.
- helical: radius 2 m about the z axis through home, 3 turns rising from 3 m to 8 m, 16 waypoints a
           turn, starting (and ending) above (2,0); land below the end.
- crop:    boustrophedon rows along x (0 -> 7.5 m) at y = 5, 4, ..., 0 and 2 m height, covering the
           field between corners (0,5) and (7.5,0); the last row ends at home, where it lands.

The agile missions, for the realistic world (rotor drag grows with speed) and the minimum-snap reference:

- lemniscate:  a figure-8 (lemniscate of Gerono, x = 4 sin s, y = 2 sin 2s), 8 m x 4 m at 2.5 m, through
               home, two laps of 32 waypoints each, at 5 m/s.
- circle_fast: a circle of radius 3 m about home at 2 m, two laps of 24 waypoints from (3, 0), at 5 m/s
               (8.3 m/s^2 centripetal: a 40 degree tilt).
- square_3x, helical_3x, crop_3x: the paper's three at three times their speed.

Every mission is NAV_TAKEOFF (straight up at home), DO_CHANGE_SPEED, the waypoints, NAV_LAND. The
speed is not a round number on purpose: it is solved so that the whole flight, as the navigator times
it (`Plan.from_mission`: climb 1 m/s, cruise at the speed, descend 0.5 m/s), lasts about as long as
the paper's runs, so that logs are comparable. Yaw (param4) is NaN ("keep heading"): the navigator
then holds the start yaw throughout, where 0 would make it turn to face north at takeoff.

Frames: GLOBAL_RELATIVE_ALT_INT (6) in .plan, GLOBAL_RELATIVE_ALT (3) in .waypoints (what MAVProxy and
Mission Planner expect); otherwise the two files of a mission hold the same items.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.mission import MissionItem
from autopilot.navigator import NavigatorConfig, Plan
from sitl.ground.mission_file import save_plan, save_waypoints

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "mission_files"
SPEED_RESOLUTION_M_S = 0.01  # the solved speed is rounded to this so the files read cleanly
HELIX_RADIUS_M, HELIX_Z0_M, HELIX_Z1_M, HELIX_TURNS, HELIX_POINTS_PER_TURN = 2.0, 3.0, 8.0, 3, 16


@dataclass(frozen=True)
class MissionSpec:
    name: str
    description: str
    target_duration_s: float | None  # the paper's flight time, which sets the speed (solve_speed)
    takeoff_alt_m: float
    waypoints: list[tuple[float, float, float]]  # ENU m from home; the vehicle lands below the last
    speed_m_s: float | None = None  # a set speed instead of one solved from target_duration_s


def square() -> MissionSpec:
    pts = [(0, 0, 2), (2, 0, 2), (2, 2, 2), (0, 2, 2), (0, 0, 2)]
    return MissionSpec("square", "square of 2 m sides at 2 m height, corner at home", 65.0, 2.0,
                       [tuple(map(float, p)) for p in pts])


def helical() -> MissionSpec:
    n = HELIX_TURNS * HELIX_POINTS_PER_TURN
    pts = []
    for i in range(n + 1):
        a = 2 * math.pi * i / HELIX_POINTS_PER_TURN
        z = HELIX_Z0_M + (HELIX_Z1_M - HELIX_Z0_M) * i / n
        # round() drops the 1e-16 float noise of cos/sin so the points print cleanly.
        pts.append((round(HELIX_RADIUS_M * math.cos(a), 9), round(HELIX_RADIUS_M * math.sin(a), 9), z))
    return MissionSpec(
        "helical", f"helix of radius {HELIX_RADIUS_M:g} m about the z axis through home, "
        f"{HELIX_TURNS} turns from {HELIX_Z0_M:g} m to {HELIX_Z1_M:g} m, {HELIX_POINTS_PER_TURN} "
        "waypoints a turn, starting above (2, 0)", 50.0, HELIX_Z0_M, pts)


def crop() -> MissionSpec:
    pts = []
    for k, y in enumerate((5.0, 4.0, 3.0, 2.0, 1.0, 0.0)):
        xs = (0.0, 7.5) if k % 2 == 0 else (7.5, 0.0)  # boustrophedon: alternate row direction
        pts += [(xs[0], y, 2.0), (xs[1], y, 2.0)]
    return MissionSpec("crop", "6 rows along x from 0 to 7.5 m at y = 5, 4, ..., 0 m, 2 m height, "
                       "alternating direction (field between corners (0,5) and (7.5,0))", 65.0, 2.0, pts)


LEMNISCATE_HALF_LENGTH_M, LEMNISCATE_HALF_WIDTH_M, LEMNISCATE_Z_M = 4.0, 2.0, 2.5
AGILE_LAPS, AGILE_SPEED_M_S = 2, 5.0
CIRCLE_RADIUS_M, CIRCLE_Z_M, CIRCLE_POINTS = 3.0, 2.0, 24
LEMNISCATE_POINTS = 32


def lemniscate() -> MissionSpec:
    pts = []
    for i in range(AGILE_LAPS * LEMNISCATE_POINTS + 1):
        a = 2 * math.pi * i / LEMNISCATE_POINTS
        pts.append((round(LEMNISCATE_HALF_LENGTH_M * math.sin(a), 9),
                    round(LEMNISCATE_HALF_WIDTH_M * math.sin(2 * a), 9), LEMNISCATE_Z_M))
    return MissionSpec("lemniscate", f"figure-8 (lemniscate of Gerono) {2 * LEMNISCATE_HALF_LENGTH_M:g} m x "
                       f"{2 * LEMNISCATE_HALF_WIDTH_M:g} m at {LEMNISCATE_Z_M:g} m through home, {AGILE_LAPS} laps "
                       f"of {LEMNISCATE_POINTS} waypoints", None, LEMNISCATE_Z_M, pts, AGILE_SPEED_M_S)


def circle_fast() -> MissionSpec:
    pts = []
    for i in range(AGILE_LAPS * CIRCLE_POINTS + 1):
        a = 2 * math.pi * i / CIRCLE_POINTS
        pts.append((round(CIRCLE_RADIUS_M * math.cos(a), 9), round(CIRCLE_RADIUS_M * math.sin(a), 9), CIRCLE_Z_M))
    return MissionSpec("circle_fast", f"circle of radius {CIRCLE_RADIUS_M:g} m about home at {CIRCLE_Z_M:g} m, "
                       f"{AGILE_LAPS} laps of {CIRCLE_POINTS} waypoints from ({CIRCLE_RADIUS_M:g}, 0)", None,
                       CIRCLE_Z_M, pts, AGILE_SPEED_M_S)


def three_times(make):
    """The paper's mission at three times the speed that makes it last as long as the paper's run."""
    def spec() -> MissionSpec:
        base = make()
        return replace(base, name=f"{base.name}_3x", description=f"{base.name} at three times its speed",
                       target_duration_s=None, speed_m_s=round(3 * solve_speed(base), 6))
    return spec


SPECS = (square, helical, crop, lemniscate, circle_fast, three_times(square), three_times(helical),
         three_times(crop))


# ---- items ---------------------------------------------------------------------------------------

def _latlon_e7(proj: LocalProjection, east: float, north: float) -> tuple[int, int]:
    lat, lon, _ = proj.to_global((east, north, 0.0))
    return round(lat * 1e7), round(lon * 1e7)


def build_items(spec: MissionSpec, speed_m_s: float, home=DEFAULT_HOME,
                frame: int = m.FRAME_GLOBAL_RELATIVE_ALT_INT) -> list[MissionItem]:
    """TAKEOFF at home, DO_CHANGE_SPEED, one NAV_WAYPOINT per point, NAV_LAND below the last point."""
    proj = LocalProjection(*home)
    nan = math.nan
    hx, hy = _latlon_e7(proj, 0.0, 0.0)
    items = [
        # Takeoff carries home's lat/lon rather than 0/0 so that QGC draws it at home, not off Africa.
        MissionItem(0, frame, m.NAV_TAKEOFF, 0.0, 0.0, 0.0, nan, hx, hy, spec.takeoff_alt_m),
        # param1 = 1: ground speed; param3 = -1: throttle unchanged; param4 = 0: absolute speed.
        MissionItem(1, m.FRAME_MISSION, m.DO_CHANGE_SPEED, 1.0, float(speed_m_s), -1.0, 0.0, 0, 0, 0.0),
    ]
    for e, n, z in spec.waypoints:
        x, y = _latlon_e7(proj, e, n)
        items.append(MissionItem(len(items), frame, m.NAV_WAYPOINT, 0.0, 0.0, 0.0, nan, x, y, z))
    x, y = _latlon_e7(proj, *spec.waypoints[-1][:2])
    items.append(MissionItem(len(items), frame, m.NAV_LAND, 0.0, 0.0, 0.0, nan, x, y, 0.0))
    return items


def flight_duration_s(items, home=DEFAULT_HOME, config: NavigatorConfig = NavigatorConfig()) -> float:
    """How long the navigator takes to fly `items` from the ground at home (takeoff to touchdown)."""
    plan = Plan.from_mission(items, LocalProjection(*home), home[2], np.zeros(3), 0.0, 0.0, config)
    return plan.end_time - plan.start_time


def solve_speed(spec: MissionSpec) -> float:
    """Cruise speed that makes the flight last spec.target_duration_s, to SPEED_RESOLUTION_M_S.

    The duration is fixed + L / v (climb and descent do not depend on v), so two timings give L."""
    t1 = flight_duration_s(build_items(spec, 1.0))
    t2 = flight_duration_s(build_items(spec, 2.0))
    length = 2.0 * (t1 - t2)
    fixed = t1 - length
    if spec.target_duration_s <= fixed:
        raise ValueError(f"{spec.name}: climb and descent alone take {fixed:.1f} s")
    v = length / (spec.target_duration_s - fixed)
    # The outer round() drops float noise (0.14 rather than 0.14000000000000001) for the files.
    return round(round(v / SPEED_RESOLUTION_M_S) * SPEED_RESOLUTION_M_S, 6)


# ---- files ---------------------------------------------------------------------------------------

def write_all(out: Path) -> list[tuple[MissionSpec, float, float]]:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for make in SPECS:
        spec = make()
        speed = spec.speed_m_s or solve_speed(spec)
        items = build_items(spec, speed)
        save_plan(out / f"{spec.name}.plan", items, DEFAULT_HOME)
        relative = [replace(it, frame=m.FRAME_GLOBAL_RELATIVE_ALT) if it.frame in m.RELATIVE_FRAMES else it
                    for it in items]
        save_waypoints(out / f"{spec.name}.waypoints", relative, DEFAULT_HOME)
        rows.append((spec, speed, flight_duration_s(items)))
    (out / "README.md").write_text(_readme(rows), encoding="utf-8")
    return rows


def _readme(rows) -> str:
    cfg = NavigatorConfig()
    lat, lon, alt = DEFAULT_HOME
    table = "\n".join(
        f"| `{s.name}` | {s.description} | {len(s.waypoints) + 3} | {v:g} | {d:.1f} | "
        f"{'-' if s.target_duration_s is None else format(s.target_duration_s, 'g')} |"
        for s, v, d in rows)
    files = ", ".join(f"`{s.name}.plan`, `{s.name}.waypoints`" for s, _, _ in rows)
    return f"""# Bundled missions

Generated by `python -m sitl.tools.make_missions` (edit `sitl/tools/make_missions.py`, not these
files, and rerun it to regenerate). Check any mission file with
`python -m sitl.ground.mission_file FILE...`.

Geometry after García & Rosero, JAMRIS 2022, in ENU metres from home, home = PX4 SITL's default
({lat}, {lon}, {alt:g} m AMSL). Each file is NAV_TAKEOFF (straight up at home), DO_CHANGE_SPEED
(ground speed), the waypoints, and NAV_LAND below the last waypoint; yaw (param4) is NaN, "keep
heading". Altitudes are relative to home: frame 6 (GLOBAL_RELATIVE_ALT_INT) in `.plan`, frame 3
(GLOBAL_RELATIVE_ALT) in `.waypoints`; otherwise the two files of a mission hold the same items.
In `.waypoints` (QGC WPL 110) row 0 is the home position, not a mission item.

The paper's three (square, helical, crop) fly at the speed that makes the flight, as the navigator
times it (`Plan.from_mission`), last about as long as the paper's run: climb at {cfg.climb_speed_m_s:g} m/s,
cruise at the speed, descend at {cfg.land_speed_m_s:g} m/s to {cfg.land_sink_m:g} m below ground
(NavigatorConfig defaults). The agile ones fly where rotor drag and tilt matter: `lemniscate` and
`circle_fast` at {AGILE_SPEED_M_S:g} m/s, the `_3x` ones at three times the paper's speed. Fly them with the
minimum-snap reference (`quadpilot gcs param set QP_TRAJ_TYPE 2`, and QP_TILT_MAX up to 60 deg) for
continuous velocity through the corners; with the default piecewise-linear reference every corner is
a step in velocity.

| mission | geometry | items | speed (m/s) | duration (s) | paper (s) |
|---|---|---|---|---|---|
{table}

Files: {files} (QGroundControl opens both formats; MAVProxy and Mission Planner read `.waypoints`).
"""


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    for spec, speed, duration in write_all(args.out):
        paper = "" if spec.target_duration_s is None else f"  (paper ~{spec.target_duration_s:g} s)"
        print(f"{spec.name:11s} speed {speed:g} m/s  duration {duration:5.1f} s{paper}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
