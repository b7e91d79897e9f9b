"""`quadpilot review` and `quadpilot log recover` on real flights: one flown to the end, one SIGKILLed."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging import foxglove
from autopilot.logging.reader import read_log
from sitl.ground.mission_file import save_plan
from sitl.tools import review
from sitl.tools.review_plots import euler_deg
from test_flight_log import validate

ROOT = Path(__file__).resolve().parents[1]
PNGS = {"path.png", "position.png", "velocity.png", "attitude.png", "inputs.png", "power.png", "solver.png",
        "estimator.png"}

pytestmark = pytest.mark.sitl


def short_mission(path: Path, hold_s: float = 0.0) -> Path:
    """Take off to 1.5 m, fly 1 m out (holding there `hold_s`), land: about 8 s of flight."""
    lat, lon, _ = LocalProjection(*DEFAULT_HOME).to_global((1.0, 0.5, 0.0))
    here = dict(x=int(round(DEFAULT_HOME[0] * 1e7)), y=int(round(DEFAULT_HOME[1] * 1e7)))
    there = dict(x=int(round(lat * 1e7)), y=int(round(lon * 1e7)))
    save_plan(path, [
        m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=1.5, **here),
        m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, z=1.5, param1=hold_s, **there),
        m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, **there),
    ], DEFAULT_HOME)
    return path


def fly_command(mission: Path, log: Path) -> list[str]:
    return [sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log)]


def cli(*argv: str) -> int:
    """The two commands through an argparse built as sitl/cli.py will build it."""
    parser = argparse.ArgumentParser(prog="quadpilot")
    sub = parser.add_subparsers(dest="command", required=True)
    review.add_review_parser(sub)
    review.add_log_parser(sub)
    args = parser.parse_args(list(argv))
    return args.func(args)


@pytest.fixture(scope="session")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("flown")
    log = d / "short.mcap"
    result = subprocess.run(fly_command(short_mission(d / "short.plan"), log), cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return log


def test_review_of_a_flown_mission_produces_every_file(flown: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "review"
    assert cli("review", str(flown), "--out", str(out), "--png") == 0
    table = capsys.readouterr().out
    for label in ("RMSE 3D", "solve time p99", "deadline misses", "fallback events", "mean shaft power",
                  "path length", "sim rx lost"):
        assert label in table
    assert {p.name for p in out.iterdir()} == PNGS | {"summary.json", "index.html"}
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "index.html").read_text()
    assert "Bokeh" in page and "completed: 3/3 items, landed" in page
    s = json.loads((out / "summary.json").read_text())
    assert s["final_state"] == "landed" and s["items_reached"] == [0, 1, 2] and not s["truncated"]
    assert 0 < s["rmse_m"] < 0.1 and s["path_length_m"] > 2.0 and 100 < s["shaft_power_w_mean"] < 200
    # (the mean is not bounded by p95: a few slow solves on a loaded machine lift it above)
    assert 0 < s["solve_ms_mean"] <= s["solve_ms_max"] and s["solve_ms_p95"] <= s["solve_ms_p99"] <= s["solve_ms_max"]
    rate = float(read_log(flown, topics=[]).metadata["quadpilot"]["control_rate_hz"])
    assert s["deadline_ms"] == pytest.approx(1e3 / rate) and s["fallback_events"] == 0
    assert 0.0 < s["estimator_position_max_m"] < 0.1  # the EKF on the default (rtk) sensors
    sim = s["mavlink"]["sim"]
    assert sim["rx"]["HIL_SENSOR"] > 1000 and sim["tx"]["HIL_ACTUATOR_CONTROLS"] > 1000
    assert sim["rx_lost"] == 0 and s["mavlink"]["gcs"]["rx"]["MISSION_ITEM_INT"] >= 3  # resent items count too


def test_compare_overlays_a_second_flight(flown: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    assert cli("review", str(flown), "--out", str(out), "--compare", str(flown)) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["compare"][0]["rmse_m"] == s["rmse_m"]  # the same flight twice: the same figures
    assert "short (2)" in capsys.readouterr().out


def test_flown_log_messages_validate_and_carry_the_run(flown: Path) -> None:
    log = read_log(flown)
    assert {"/tf", "/tf_static", "/pose/truth", "/pose/estimate", "/pose/reference", "/mission/path",
            "/location", "/log", "/mavlink/sim", "/mavlink/gcs"} <= set(log.topics)
    for topic, messages in log.topics.items():
        if topic in foxglove.TOPICS:
            assert log.channels[topic].schema_name == foxglove.TOPICS[topic]
        for msg in messages:
            validate(msg, log.channels[topic].schema, topic)
    meta = log.metadata["quadpilot"]
    for key in ("quadpilot_version", "controller", "seed", "ocp", "mission_file", "casadi_version"):
        assert key in meta, key
    names = {a.name for a in log.attachments}
    assert {"parameters.json", "short.plan"} <= names
    params = json.loads(next(a for a in log.attachments if a.name == "parameters.json").data)
    assert params["ocp"]["horizon"] > 0 and params["autopilot"]["controller"] == meta["controller"]


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(c) for c in (task / "children").read_text().split()]
    return kids


def test_sigkilled_flight_is_reviewed_and_recovered(tmp_path: Path, capsys) -> None:
    log = tmp_path / "killed.mcap"
    mission = short_mission(tmp_path / "long.plan", hold_s=30.0)
    fly = subprocess.Popen(fly_command(mission, log), cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        flown_s = 0.0
        while flown_s < 4.0:  # some flight on disk: the log is flushed every sim second
            assert fly.poll() is None and time.monotonic() < deadline, fly.stderr.read() if fly.poll() else ""
            time.sleep(0.5)
            if log.exists():
                ref = read_log(log, topics=["/reference"]).topics.get("/reference", [])
                flown_s = ref[-1]["t"] - ref[0]["t"] if ref else 0.0
        pilot = [p for p in _children(fly.pid) if b"autopilot" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(pilot) == 1
        os.kill(pilot[0], signal.SIGKILL)
        assert fly.wait(60) != 0  # the ground station sees the autopilot die and gives up
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.wait()
    cut = read_log(log)
    assert cut.truncated and len(cut.topics["/reference"]) > 150

    out = tmp_path / "review"
    assert cli("review", str(log), "--out", str(out), "--png") == 0
    printed = capsys.readouterr().out
    assert "cut short" in printed and "log recover" in printed
    assert {p.name for p in out.iterdir()} == PNGS | {"summary.json", "index.html"}
    s = json.loads((out / "summary.json").read_text())
    assert s["truncated"] and s["truncation"] and s["flight_time_s"] > 3.0
    assert "cut short" in (out / "index.html").read_text()

    fixed = tmp_path / "fixed.mcap"
    assert cli("log", "recover", str(log), str(fixed)) == 0
    assert "cut short" in capsys.readouterr().out
    whole = read_log(fixed)
    assert not whole.truncated and whole.topics == cut.topics and whole.attachments == cut.attachments
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == sum(len(v) for v in cut.topics.values())


# --- the interactive page in a real browser ------------------------------------------------------

# Every plot of the page, and the glyphs each draws for a flight (named "<glyph>:<flight index>")
PLOTS = {"events": "events", "path_xy": "path_xy", "altitude": "altitude", "tracking_error": "tracking_error",
         "attitude": "attitude", "rates": "rates", "thrusts": "thrusts", "power": "power", "energy": "energy",
         "solver": "solver", "innovations": "innovations", "estimator_error": "estimator_error"}
# The Bokeh models of the page by name, and how many plot canvases were drawn.
PAGE_CHECK = """(() => {
  const names = [];
  for (const m of Bokeh.documents[0].all_models) { if (m.name) names.push(m.name); }
  let canvases = 0;
  const walk = (root) => { for (const el of root.querySelectorAll('*')) {
    if (el.tagName === 'CANVAS' && el.width > 0) canvases++; if (el.shadowRoot) walk(el.shadowRoot); } };
  walk(document);
  return {names, canvases};
})()"""


def _browser():
    from chromium import find_chromium, render
    if find_chromium() is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; .ci/run does it)")
    return render


@pytest.fixture(scope="session")
def flown_on_truth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same mission as `flown`, on the true state with ideal sensors: a second, different flight."""
    d = tmp_path_factory.mktemp("truth")
    log = d / "truth.mcap"
    cmd = fly_command(short_mission(d / "short.plan"), log) + ["--estimator", "truth", "--sensors", "ideal"]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return log


def test_report_renders_in_chromium_with_every_plot(flown: Path, tmp_path: Path) -> None:
    render = _browser()
    out = tmp_path / "page"
    assert cli("review", str(flown), "--out", str(out)) == 0
    assert {p.name for p in out.iterdir()} == {"summary.json", "index.html"}  # PNGs only with --png
    page = (out / "index.html").read_text()
    for card in ("tracking RMSE", "max error", "energy", "solve time p99", "failsafes", "estimator error",
                 "completed: 3/3 items, landed"):
        assert card in page, card
    shown = render(out / "index.html", PAGE_CHECK)
    assert shown.errors == [] and shown.requests == []  # offline: BokehJS is inlined
    names = set(shown.value["names"])
    for plot, glyph in PLOTS.items():
        assert plot in names and f"{glyph}:0" in names, plot
    assert shown.value["canvases"] >= len(PLOTS)
    assert shown.screenshot[:8] == b"\x89PNG\r\n\x1a\n" and len(shown.screenshot) > 100_000  # drawn, not blank


def test_report_compares_two_flights(flown: Path, flown_on_truth: Path, tmp_path: Path) -> None:
    render = _browser()
    out = tmp_path / "cmp"
    assert cli("review", str(flown), "--out", str(out), "--compare", str(flown_on_truth)) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["compare"][0]["estimator"] == "truth" and s["estimator"] == "ekf"
    page = (out / "index.html").read_text()
    assert page.count("completed: 3/3 items, landed") == 2
    shown = render(out / "index.html", PAGE_CHECK)
    assert shown.errors == []
    names = set(shown.value["names"])
    for glyph in ("path_xy", "altitude", "tracking_error", "thrusts", "power", "solver", "events"):
        assert {f"{glyph}:0", f"{glyph}:1"} <= names, glyph  # both flights drawn


# --- ULog export, read back by PX4's own parser ---------------------------------------------------

ULOG_TOPICS = {"vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
               "vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth",
               "vehicle_local_position_setpoint", "actuator_motors", "actuator_outputs", "battery_status",
               "vehicle_status"}


def test_ulog_export_reads_back_in_pyulog(flown: Path, tmp_path: Path, capsys) -> None:
    from pyulog import ULog

    out = tmp_path / "short.ulg"
    assert cli("log", "export", str(flown), "--ulog", str(out)) == 0
    assert "vehicle_local_position" in capsys.readouterr().out
    ulog = ULog(str(out))
    assert {d.name for d in ulog.data_list} == ULOG_TOPICS
    log = read_log(flown)
    data = {d.name: d.data for d in ulog.data_list}

    truth = data["vehicle_local_position_groundtruth"]
    t = log.array("/vehicle/truth", "t")
    assert np.array_equal(truth["timestamp"], np.round(t * 1e6).astype(np.uint64))  # sim time in µs
    p = log.array("/vehicle/truth", "position")
    assert np.allclose(truth["x"], p[:, 1], atol=1e-6) and np.allclose(truth["z"], -p[:, 2], atol=1e-6)  # NED
    assert truth["z"].min() < -1.4  # flew up to 1.5 m: negative down
    est = data["vehicle_local_position"]
    assert len(est["timestamp"]) == len(log.topics["/estimator/state"])
    assert abs(est["ref_lat"][0] - DEFAULT_HOME[0]) < 1e-9
    # Level and heading east in ENU is heading 90 deg in NED: q = [cos 45, 0, 0, sin 45]
    q = np.column_stack([data["vehicle_attitude_groundtruth"][f"q[{k}]"] for k in range(4)])
    yaw_ned = np.degrees(np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2)))
    yaw_enu = euler_deg(log.array("/vehicle/truth", "quaternion"))[:, 2]
    assert np.allclose(np.mod(yaw_ned + yaw_enu - 90 + 180, 360) - 180, 0, atol=1e-3)
    motors = data["actuator_motors"]
    flying = ~np.isnan(motors["control[0]"])
    assert flying.any() and 0.2 < np.nanmean(motors["control[0]"]) < 0.9 and np.isnan(motors["control[5]"]).all()
    battery = data["battery_status"]
    assert battery["remaining"][0] > battery["remaining"][-1] and battery["voltage_v"].max() <= 16.8
    assert 3 in set(data["vehicle_status"]["nav_state"])  # AUTO_MISSION
    assert len(ulog.logged_messages) == len(log.topics["/log"]) > 0
    assert ulog.msg_info_dict["sys_name"] == "quadpilot"
    assert ulog.initial_parameters["MIS_TAKEOFF_ALT"] == pytest.approx(
        json.loads(next(a for a in log.attachments if a.name == "parameters.json").data)["params"]["MIS_TAKEOFF_ALT"])


# --- the Foxglove layout ----------------------------------------------------------------------------


def _mosaic_panels(node) -> list[str]:
    return [node] if isinstance(node, str) else _mosaic_panels(node["first"]) + _mosaic_panels(node["second"])


def test_foxglove_layout_draws_what_a_flown_log_carries(flown: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "quadpilot.json"
    assert cli("review", "--foxglove-layout", str(out)) == 0
    assert "Import from file" in capsys.readouterr().out
    layout = json.loads(out.read_text())
    panels = _mosaic_panels(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])
    assert {p.split("!")[0] for p in panels} == {"3D", "Plot", "RosOut"}  # 3D, plots, the log panel
    log = read_log(flown)
    script = next(iter(layout["userNodes"].values()))["sourceCode"]
    script_output = "/studio_script/tracking_error"
    assert f'output = "{script_output}"' in script
    for topic in ("/vehicle/truth", "/reference"):  # the script's inputs, and the fields it reads
        assert f'"{topic}"' in script and "position" in log.topics[topic][0]
    config = layout["configById"]
    three_d = config["3D!quadpilot"]
    assert three_d["followTf"] == "base_link" and log.topics["/tf"][0]["child_frame_id"] == "base_link"
    for topic in three_d["topics"]:
        assert log.topics.get(topic), topic
    assert config["RosOut!log"]["topicToRender"] == "/log" and log.topics["/log"]
    plotted = [p["value"] for name, c in config.items() if name.startswith("Plot!") for p in c["paths"]]
    assert len(plotted) >= 6
    for path in plotted:
        topic, field = path.rsplit(".", 1)
        if topic == script_output:
            assert field in {"x", "y", "z", "norm"}
        else:
            assert isinstance(log.topics[topic][0][field], float), path
