"""Mission files on disk <-> `MissionItem`s: QGC .plan (JSON) and QGC WPL 110 (.waypoints / .txt).

Ground-station scripts load a file here and upload the items over MAVLink; nothing here touches the
wire. Every problem with a file is a `MissionFileError` whose message is one line naming the file and
what is wrong, so a command-line tool can print it as is instead of a traceback.

Conventions (shared/INTEROP.md, "Mission files"):
- Lat/lon become degrees x 1e7 integers, exactly as MISSION_ITEM_INT carries them, and the writers
  print them with all seven decimals so a saved file loads back to the same integers. Params 5/6 of
  non-global frames (unused by the commands we fly) are scaled the same way, so they round-trip too.
- .plan: `null` params mean NaN (QGC's convention); ComplexItems (survey, corridor scan, structure
  scan) are refused, since expanding them means reimplementing QGC's planners. .plan has no
  "current" flag, so items load with current = 0.
- WPL 110: the first row is the home position and is NOT a mission item. That is ArduPilot's
  convention (its mission seq 0 is home, so Mission Planner writes home there, and MAVProxy's
  `wp load` uploading the row as seq 0 sets home on ArduPilot). Our autopilot, like PX4, keeps home
  apart from the mission, so row 0 becomes `MissionFile.home` and row 1 item 0. Items are
  renumbered from 0 whatever seq the file gives. Columns may be separated by tabs or spaces (as
  MAVProxy reads them); blank lines and lines starting with '#' are skipped.
- A home row or plannedHomePosition at lat = lon = 0 means "no home"; `MissionFile.home` is None.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from autopilot import mission as m
from autopilot.mission import MissionItem

PLAN_FILE_TYPE = "Plan"
WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = ("seq", "current", "frame", "command", "param1", "param2", "param3", "param4",
               "lat", "lon", "alt", "autocontinue")
_WPL_INT_COLUMNS = {"seq", "current", "frame", "command", "autocontinue"}
# MAVLink field widths (command uint16, the others uint8): a 400-digit "command" is refused here
# rather than echoed back in full by check_item.
_INT_MAX = {"command": 65535, "frame": 255, "current": 255, "autocontinue": 255}
_PLAN_SUFFIXES = (".plan",)
_WPL_SUFFIXES = (".waypoints", ".txt")
_E7 = 10_000_000

Home = tuple[float, float, float]  # lat deg, lon deg, alt m AMSL


class MissionFileError(Exception):
    """A mission file that cannot be read; str() is one line: '<path>: <what is wrong>'."""

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class MissionFile:
    items: list[MissionItem]  # seq 0..n-1, checked with mission.check_mission
    home: Home | None  # planned home (lat deg, lon deg, alt m AMSL), None if the file has none
    path: Path


# ---- loading ------------------------------------------------------------------------------------

def load_mission(path) -> MissionFile:
    """Read a .plan or WPL 110 file (by suffix; other suffixes by content) and check its items."""
    path = Path(path)
    text = _read_text(path)
    suffix = path.suffix.lower()
    is_plan = suffix in _PLAN_SUFFIXES or (suffix not in _WPL_SUFFIXES and text.lstrip().startswith("{"))
    items, home, where = _parse_plan(path, text) if is_plan else _parse_wpl(path, text)
    if not items:
        raise MissionFileError(path, "no mission items")
    try:
        m.check_mission(items)
    except m.MissionError as e:
        loc = where[e.seq] if 0 <= e.seq < len(where) else f"item {e.seq}"
        raise MissionFileError(path, f"{loc}: {e.reason}") from None
    return MissionFile(items, home, path)


def _read_text(path: Path) -> str:
    try:
        # utf-8-sig: files saved by Windows tools may start with a byte-order mark.
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MissionFileError(path, "no such file") from None
    except IsADirectoryError:
        raise MissionFileError(path, "is a directory, not a mission file") from None
    except UnicodeDecodeError:
        raise MissionFileError(path, "not a text file (not UTF-8)") from None
    except OSError as e:
        raise MissionFileError(path, f"cannot read: {e.strerror or e}") from None


def _to_e7(path: Path, where: str, deg: float) -> int:
    """Degrees -> degrees x 1e7. NaN means "not given" (0, which the navigator reads as "here")."""
    if math.isnan(deg):
        return 0
    e7 = deg * _E7
    if math.isinf(e7):
        raise MissionFileError(path, f"{where}: latitude/longitude out of range")
    return round(e7)


def _parse_plan(path: Path, text: str) -> tuple[list[MissionItem], Home | None, list[str]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(path, f"not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise MissionFileError(path, "not JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise MissionFileError(path, "not a QGC plan (the top level is not a JSON object)")
    file_type = doc.get("fileType")
    if file_type != PLAN_FILE_TYPE:
        got = "missing" if file_type is None else repr(file_type)[:40]
        raise MissionFileError(path, f"fileType is {got}, expected {PLAN_FILE_TYPE!r}")
    mission = doc.get("mission")
    raw_items = mission.get("items") if isinstance(mission, dict) else None
    if not isinstance(raw_items, list):
        raise MissionFileError(path, "no mission.items list")

    items, where = [], []
    for k, raw in enumerate(raw_items):
        loc = f"mission item {k}"
        if not isinstance(raw, dict):
            raise MissionFileError(path, f"{loc}: not a JSON object")
        kind = raw.get("type")
        if kind == "ComplexItem":
            name = str(raw.get("complexItemType", "complex"))[:40]
            raise MissionFileError(path, f"{loc}: ComplexItem ({name}) is not supported, only SimpleItem")
        if kind != "SimpleItem":
            raise MissionFileError(path, f"{loc}: type is {str(kind)[:40]!r}, expected 'SimpleItem'")
        command = _json_int(path, loc, raw, "command")
        frame = _json_int(path, loc, raw, "frame")
        params = raw.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(path, f"{loc}: params must be a list of 7 numbers or null")
        p = [_json_float(path, f"{loc} params[{i}]", v) for i, v in enumerate(params)]
        auto = raw.get("autoContinue", True)
        if not isinstance(auto, (bool, int)):
            raise MissionFileError(path, f"{loc}: autoContinue must be true or false")
        items.append(MissionItem(
            seq=k, frame=frame, command=command, param1=p[0], param2=p[1], param3=p[2], param4=p[3],
            x=_to_e7(path, loc, p[4]), y=_to_e7(path, loc, p[5]), z=p[6], autocontinue=int(bool(auto))))
        where.append(loc)

    home = None
    if "plannedHomePosition" in mission:
        raw_home = mission["plannedHomePosition"]
        if not isinstance(raw_home, list) or len(raw_home) < 3:
            raise MissionFileError(path, "plannedHomePosition must be [lat, lon, alt]")
        lat, lon, alt = (_json_float(path, f"plannedHomePosition[{i}]", v) for i, v in enumerate(raw_home[:3]))
        home = _home_or_none(lat, lon, alt)
    return items, home, where


def _json_int(path: Path, loc: str, raw: dict, key: str) -> int:
    v = raw.get(key)
    # bool is an int in Python; a JSON `true` here is a mistake, not command 1.
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        raise MissionFileError(path, f"{loc}: {key} must be an integer, got {json.dumps(v)[:40]}")
    if not 0 <= v <= _INT_MAX[key]:
        raise MissionFileError(path, f"{loc}: {key} must be 0..{_INT_MAX[key]}, got {str(v)[:40]}")
    return int(v)


def _json_float(path: Path, loc: str, v) -> float:
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MissionFileError(path, f"{loc}: {json.dumps(v)[:40]} is not a number")
    try:
        return float(v)
    except OverflowError:  # a JSON integer too big for a float
        raise MissionFileError(path, f"{loc}: number out of range") from None


def _home_or_none(lat: float, lon: float, alt: float) -> Home | None:
    if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
        return None
    return (lat, lon, alt)


def _parse_wpl(path: Path, text: str) -> tuple[list[MissionItem], Home | None, list[str]]:
    lines = text.splitlines()
    header = lines[0].strip() if lines else ""
    if header != WPL_HEADER:
        got = "an empty file" if not text.strip() else f"{header[:40]!r}"
        raise MissionFileError(path, f"bad header: expected {WPL_HEADER!r}, got {got}")

    rows = []  # (line number, fields by column name)
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cols = line.split()
        if len(cols) != len(WPL_COLUMNS):
            raise MissionFileError(path, f"line {n}: {len(cols)} columns, expected {len(WPL_COLUMNS)}")
        rows.append((n, {name: _wpl_number(path, n, c, name, s)
                         for c, (name, s) in enumerate(zip(WPL_COLUMNS, cols), start=1)}))

    home = None
    if rows:
        _, h = rows.pop(0)  # row 0 is home, not a mission item
        home = _home_or_none(h["lat"], h["lon"], h["alt"])
    items, where = [], []
    for k, (n, r) in enumerate(rows):
        loc = f"line {n} (item {k})"
        items.append(MissionItem(
            seq=k, frame=r["frame"], command=r["command"], param1=r["param1"], param2=r["param2"],
            param3=r["param3"], param4=r["param4"], x=_to_e7(path, loc, r["lat"]),
            y=_to_e7(path, loc, r["lon"]), z=r["alt"], autocontinue=r["autocontinue"], current=r["current"]))
        where.append(loc)
    return items, home, where


def _wpl_number(path: Path, line: int, col: int, name: str, s: str):
    where = f"line {line}, column {col} ({name})"
    try:
        v = float(s)
    except ValueError:
        raise MissionFileError(path, f"{where}: {s[:40]!r} is not a number") from None
    if name not in _WPL_INT_COLUMNS:
        return v
    # Some writers print "3.0" for a frame: accept integral values, refuse 3.5.
    top = _INT_MAX.get(name, math.inf)
    if not (v.is_integer() and 0 <= v <= top):
        span = "" if math.isinf(top) else f" 0..{top}"
        raise MissionFileError(path, f"{where}: {s[:40]!r} is not an integer{span}")
    return int(v)


# ---- saving -------------------------------------------------------------------------------------

def save_plan(path, items, home: Home | None) -> None:
    """Write a .plan in QGC's layout (PX4 quadrotor) that `load_mission` reads back to the same items.

    With home None, plannedHomePosition is left out (QGC then refuses the file; we read it fine)."""
    mission: dict = {
        "cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
        "items": [_plan_item(k, it) for k, it in enumerate(items)],
        "vehicleType": 2, "version": 2,  # firmware 12 = PX4, vehicle 2 = quadrotor
    }
    if home is not None:
        mission["plannedHomePosition"] = [float(v) for v in home]
    doc = {
        "fileType": PLAN_FILE_TYPE, "groundStation": "QGroundControl", "version": 1,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": mission,
    }
    # allow_nan=False: NaN has been turned into null; anything left (inf) is not valid JSON.
    text = json.dumps(doc, indent=4, sort_keys=True, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


def _plan_item(k: int, it: MissionItem) -> dict:
    params = [it.param1, it.param2, it.param3, it.param4, it.x / _E7, it.y / _E7, it.z]
    return {
        "autoContinue": bool(it.autocontinue), "command": it.command, "doJumpId": k + 1,
        "frame": it.frame, "params": [None if math.isnan(v) else float(v) for v in params],
        "type": "SimpleItem",
    }


def save_waypoints(path, items, home: Home | None) -> None:
    """Write a QGC WPL 110 file: home as row 0, then the items as rows 1..n.

    With home None the home row is all zeros, which `load_mission` reads back as no home."""
    lat, lon, alt = home if home is not None else (0.0, 0.0, 0.0)
    # Home is a plain float triple, so it is printed with repr (shortest exact form), not as e7.
    rows = [["0", "1", str(m.FRAME_GLOBAL), str(m.NAV_WAYPOINT), "0", "0", "0", "0",
             _num(lat), _num(lon), _num(alt), "1"]]
    for k, it in enumerate(items, start=1):
        rows.append([str(k), str(it.current), str(it.frame), str(it.command),
                     _num(it.param1), _num(it.param2), _num(it.param3), _num(it.param4),
                     _e7_str(it.x), _e7_str(it.y), _num(it.z), str(it.autocontinue)])
    text = WPL_HEADER + "\n" + "".join("\t".join(r) + "\n" for r in rows)
    Path(path).write_text(text, encoding="utf-8")


def _num(v: float) -> str:
    """Shortest text that reads back to the same float ('nan' for NaN, as QGC and MAVProxy print)."""
    v = float(v)
    return "nan" if math.isnan(v) else repr(v)


def _e7_str(v: int) -> str:
    """Degrees x 1e7 -> exact decimal degrees with seven decimals (no float rounding on the way)."""
    q, r = divmod(abs(int(v)), _E7)
    return f"{'-' if v < 0 else ''}{q}.{r:07d}"


if __name__ == "__main__":  # `python -m sitl.ground.mission_file FILE...`: check files, print a summary
    import sys

    status = 0
    for arg in sys.argv[1:]:
        try:
            mf = load_mission(arg)
        except MissionFileError as e:
            print(e, file=sys.stderr)
            status = 1
            continue
        print(f"{arg}: {len(mf.items)} items, home {mf.home}")
    sys.exit(status)


def bundled(name: str) -> Path:
    """A mission of mission_files/ by name (e.g. "helical.plan"): from the current directory's
    mission_files/ (a checkout, where the README's commands run) or the source tree's."""
    for folder in (Path.cwd() / "mission_files", Path(__file__).resolve().parents[2] / "mission_files"):
        if (folder / name).is_file():
            return folder / name
    raise MissionFileError(Path("mission_files") / name, "not found: run from the quadpilot checkout")
