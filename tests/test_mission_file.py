"""Mission files: the bundled missions, .plan / WPL 110 round trips, and one-line errors for bad files."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.mission import MissionItem
from autopilot.navigator import Plan
from sitl.ground.mission_file import MissionFileError, load_mission, save_plan, save_waypoints
from sitl.tools import make_missions

BUNDLED = Path(__file__).resolve().parents[1] / "mission_files"
PAPER_DURATION_S = {"square": 65.0, "helical": 50.0, "crop": 65.0}
BUNDLED_FILES = [BUNDLED / f"{name}.{ext}" for name in PAPER_DURATION_S for ext in ("plan", "waypoints")]
# The int and non-int relative/AMSL frames mean the same to us; the two formats use one each.
SAME_FRAME = {m.FRAME_GLOBAL_RELATIVE_ALT: m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.FRAME_GLOBAL: m.FRAME_GLOBAL_INT}


def key(item: MissionItem, normalise_frame: bool = False) -> tuple:
    """Comparable form of an item: NaN != NaN, so NaNs become a marker."""
    if normalise_frame:
        item = dataclasses.replace(item, frame=SAME_FRAME.get(item.frame, item.frame))
    return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in dataclasses.astuple(item))


def keys(items, normalise_frame: bool = False) -> list[tuple]:
    return [key(it, normalise_frame) for it in items]


def duration_s(mf) -> float:
    home = mf.home
    plan = Plan.from_mission(mf.items, LocalProjection(*home), home[2], np.zeros(3), 0.0, 0.0)
    return plan.end_time - plan.start_time


# ---- bundled missions ---------------------------------------------------------------------------

@pytest.mark.parametrize("path", BUNDLED_FILES, ids=lambda p: p.name)
def test_bundled_file_loads_and_checks(path):
    mf = load_mission(path)
    m.check_mission(mf.items)
    assert mf.home == DEFAULT_HOME
    assert [it.seq for it in mf.items] == list(range(len(mf.items)))
    assert mf.items[0].command == m.NAV_TAKEOFF
    assert mf.items[1].command == m.DO_CHANGE_SPEED and mf.items[1].param1 == 1.0
    assert mf.items[-1].command == m.NAV_LAND
    nav_frames = {it.frame for it in mf.items if it.command in m.NAV_COMMANDS}
    assert nav_frames == {m.FRAME_GLOBAL_RELATIVE_ALT_INT if path.suffix == ".plan" else m.FRAME_GLOBAL_RELATIVE_ALT}


@pytest.mark.parametrize("name", PAPER_DURATION_S)
def test_plan_and_waypoints_hold_the_same_items(name):
    plan = load_mission(BUNDLED / f"{name}.plan")
    wpl = load_mission(BUNDLED / f"{name}.waypoints")
    assert keys(plan.items, True) == keys(wpl.items, True)
    assert plan.home == wpl.home


@pytest.mark.parametrize("name", PAPER_DURATION_S)
def test_bundled_files_are_what_the_generator_writes(name, tmp_path):
    """The checked-in files are not stale: regenerating gives the same bytes."""
    make_missions.write_all(tmp_path)
    for ext in ("plan", "waypoints"):
        assert (tmp_path / f"{name}.{ext}").read_text() == (BUNDLED / f"{name}.{ext}").read_text()


@pytest.mark.parametrize("path", BUNDLED_FILES, ids=lambda p: p.name)
def test_bundled_durations_match_the_paper(path):
    target = PAPER_DURATION_S[path.stem]
    assert duration_s(load_mission(path)) == pytest.approx(target, rel=0.15)


def test_bundled_geometry():
    proj = LocalProjection(*DEFAULT_HOME)

    def enu(items):
        return np.array([proj.to_enu(it.lat_deg, it.lon_deg, DEFAULT_HOME[2])[:2].tolist() + [it.z]
                         for it in items if it.command == m.NAV_WAYPOINT])

    square = enu(load_mission(BUNDLED / "square.plan").items)
    np.testing.assert_allclose(square, [[0, 0, 2], [2, 0, 2], [2, 2, 2], [0, 2, 2], [0, 0, 2]], atol=0.01)
    helix = enu(load_mission(BUNDLED / "helical.plan").items)
    np.testing.assert_allclose(np.hypot(helix[:, 0], helix[:, 1]), 2.0, atol=0.01)
    np.testing.assert_allclose(helix[0], [2, 0, 3], atol=0.01)
    assert helix[-1, 2] == pytest.approx(8.0) and np.all(np.diff(helix[:, 2]) > 0)
    crop = enu(load_mission(BUNDLED / "crop.plan").items)
    assert crop[:, 0].min() == pytest.approx(0.0, abs=0.01) and crop[:, 0].max() == pytest.approx(7.5, abs=0.01)
    assert crop[:, 1].min() == pytest.approx(0.0, abs=0.01) and crop[:, 1].max() == pytest.approx(5.0, abs=0.01)


# ---- round trips --------------------------------------------------------------------------------

def awkward_items() -> list[MissionItem]:
    """Items that exercise the exact paths: negative and extreme lat/lon, NaN params, odd floats."""
    return [
        MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=12.345678901234),
        MissionItem(1, m.FRAME_MISSION, m.DO_CHANGE_SPEED, 1.0, 0.1 + 0.2, -1.0, 0.0),
        MissionItem(2, m.FRAME_GLOBAL_INT, m.NAV_WAYPOINT, 2.5, 0.0, 0.0, 90.0, -337_654_321, -1_799_999_999, 501.2),
        MissionItem(3, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_WAYPOINT, 0.0, 1.0, 0.0, math.nan, 899_999_999, 1_234, 1e-7),
        MissionItem(4, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, x=-9, y=7, z=3.0, autocontinue=0),
        MissionItem(5, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_RETURN_TO_LAUNCH),
        MissionItem(6, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=473_977_420, y=85_455_940),
    ]


@pytest.mark.parametrize("save", [save_plan, save_waypoints])
@pytest.mark.parametrize("home", [(-33.8688197, 151.2092955, 58.25), None])
def test_save_load_round_trip(tmp_path, save, home):
    path = tmp_path / ("m.plan" if save is save_plan else "m.waypoints")
    items = awkward_items()
    save(path, items, home)
    mf = load_mission(path)
    assert keys(mf.items) == keys(items)
    assert mf.home == home and mf.path == path


def test_round_trip_of_bundled_files(tmp_path):
    for path in BUNDLED_FILES:
        mf = load_mission(path)
        out = tmp_path / path.name
        (save_plan if path.suffix == ".plan" else save_waypoints)(out, mf.items, mf.home)
        assert keys(load_mission(out).items) == keys(mf.items)
        assert out.read_text() == path.read_text()


def test_reads_files_as_ground_stations_write_them(tmp_path):
    """Spaces instead of tabs, CRLF, %f-style numbers, a BOM; JSON without optional keys."""
    wpl = tmp_path / "mp.txt"
    wpl.write_bytes("\ufeffQGC WPL 110\r\n"
                    "0 1 0 16 0 0 0 0 47.39774200 8.54559400 488.000000 1\r\n"
                    "1 0 3 22.0 0.000000 0 0 0 0.00000000 0.00000000 10.000000 1\r\n"
                    "\r\n".encode())
    mf = load_mission(wpl)
    assert [it.command for it in mf.items] == [m.NAV_TAKEOFF] and mf.items[0].z == 10.0
    assert mf.home == (47.397742, 8.545594, 488.0)

    plan = tmp_path / "q.plan"
    plan.write_text(json.dumps({"fileType": "Plan", "mission": {"items": [
        {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, None, 47.5, 8.5, 20]}]}}))
    mf = load_mission(plan)
    assert mf.home is None and mf.items[0].x == 475_000_000 and math.isnan(mf.items[0].param4)


# ---- bad files ----------------------------------------------------------------------------------

GOOD_PLAN_ITEM = {"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                  "params": [0, 0, 0, None, 47.4, 8.5, 10]}


def plan_text(items, **top) -> str:
    doc = {"fileType": "Plan", "version": 1, "mission": {"items": items, "plannedHomePosition": [47.4, 8.5, 488]}}
    doc.update(top)
    return json.dumps(doc)


WPL_HOME = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.4\t8.5\t488\t1\n"
WPL_ROW = "1\t0\t3\t16\t0\t0\t0\t0\t47.4\t8.5\t10\t1\n"

BAD_FILES = {
    # name: (file name, content, words the message must contain)
    "bad_json": ("m.plan", '{"fileType": "Plan", "mission": {', "not JSON"),
    "empty_plan_file": ("m.plan", "", "not JSON"),
    "not_an_object": ("m.plan", "[1, 2]", "not a JSON object"),
    "wrong_file_type": ("m.plan", plan_text([GOOD_PLAN_ITEM], fileType="Mission"), "fileType"),
    "no_items": ("m.plan", '{"fileType": "Plan", "mission": {}}', "mission.items"),
    "complex_item": ("m.plan", plan_text([GOOD_PLAN_ITEM, {"type": "ComplexItem", "complexItemType": "survey"}]),
                     "ComplexItem"),
    "short_params": ("m.plan", plan_text([dict(GOOD_PLAN_ITEM, params=[0, 0, 0])]), "params"),
    "string_param": ("m.plan", plan_text([dict(GOOD_PLAN_ITEM, params=[0, 0, "x", 0, 47.4, 8.5, 10])]),
                     "not a number"),
    "plan_unsupported_command": ("m.plan", plan_text([GOOD_PLAN_ITEM, dict(GOOD_PLAN_ITEM, command=999)]),
                                 "command 999 is not supported"),
    "plan_unsupported_frame": ("m.plan", plan_text([dict(GOOD_PLAN_ITEM, frame=1)]), "frame 1"),
    "plan_empty_mission": ("m.plan", plan_text([]), "no mission items"),
    "bad_header": ("m.waypoints", "QGC WPL 100\n" + WPL_ROW, "bad header"),
    "empty_wpl_file": ("m.waypoints", "", "bad header"),
    "bad_column_count": ("m.waypoints", WPL_HOME + WPL_ROW + "2\t0\t3\t16\t0\t0\t0\t47.4\t8.5\t10\t1\n",
                         "line 4: 11 columns, expected 12"),
    "non_numeric": ("m.waypoints", WPL_HOME + "1\t0\t3\t16\t0\t0\t0\t0\tnorth\t8.5\t10\t1\n",
                    "line 3, column 9 (lat)"),
    "fractional_command": ("m.waypoints", WPL_HOME + "1\t0\t3\t16.5\t0\t0\t0\t0\t47.4\t8.5\t10\t1\n",
                           "column 4 (command)"),
    "wpl_unsupported_command": ("m.waypoints", WPL_HOME + WPL_ROW + WPL_ROW.replace("\t16\t", "\t30\t", 1),
                                "line 4 (item 1): command 30 is not supported"),
    "infinite_latitude": ("m.waypoints", WPL_HOME + "1\t0\t3\t16\t0\t0\t0\t0\tinf\t8.5\t10\t1\n", "out of range"),
    "wpl_home_only": ("m.waypoints", WPL_HOME, "no mission items"),
    "wpl_header_only": ("m.waypoints", "QGC WPL 110\n", "no mission items"),
}


def assert_one_line_error(exc: MissionFileError, path: Path, words: str) -> None:
    msg = str(exc)
    assert "\n" not in msg and len(msg) < 200 + len(str(path)), msg
    assert path.name in msg and words in msg, msg


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_file_gives_one_line_error(tmp_path, case):
    name, content, words = BAD_FILES[case]
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(MissionFileError) as info:
        load_mission(path)
    assert_one_line_error(info.value, path, words)
    assert info.value.__cause__ is None  # raised from None: no chained traceback to print


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.plan"
    with pytest.raises(MissionFileError) as info:
        load_mission(path)
    assert_one_line_error(info.value, path, "no such file")


def test_directory_and_binary_file(tmp_path):
    with pytest.raises(MissionFileError, match="directory"):
        load_mission(tmp_path)
    path = tmp_path / "blob.waypoints"
    path.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(MissionFileError) as info:
        load_mission(path)
    assert_one_line_error(info.value, path, "not a text file")
