"""`quadpilot campaign`: specs refused before any flight, and campaigns of real SITL flights on a
local Ray (a worker killed mid-run, --resume, the same rows from the same seed), judged from the
result rows and the MCAP logs they point to."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl.cli import main
from sitl.tools import campaign, campaign_report, campaign_spec, summary

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "mission_files" / "campaigns" / "smoke.toml"

GOOD = """\
[campaign]
name = "t"
seed = 3

[fixed]
mission = "square"
estimator = "truth"

[grid]
controller = ["nmpc-aero", "lqi"]

[montecarlo]
samples = 2
mass_scale = { uniform = [0.9, 1.1] }
wind = [{ normal = [0, 1] }, { normal = [0, 1] }, 0]
"""


def spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def test_spec_expands_to_seeded_rows_shared_by_controllers(tmp_path):
    c = campaign_spec.load(spec(tmp_path, GOOD))
    assert len(c.rows) == 4 and c.sampled == ("mass_scale", "wind")
    by_sample = [[r for r in c.rows if r["sample"] == k] for k in (0, 1)]
    for pair in by_sample:  # both controllers meet the same draw and the same sensor seed
        assert {r["controller"] for r in pair} == {"nmpc-aero", "lqi"}
        assert pair[0]["seed"] == pair[1]["seed"] and pair[0]["wind"] == pair[1]["wind"]
    assert by_sample[0][0]["seed"] != by_sample[1][0]["seed"]
    assert by_sample[0][0]["mass_scale"] != by_sample[1][0]["mass_scale"]
    assert len({r["id"] for r in c.rows}) == 4
    assert [r["id"] for r in campaign_spec.load(spec(tmp_path, GOOD)).rows] == [r["id"] for r in c.rows]
    other = campaign_spec.load(spec(tmp_path, GOOD.replace("seed = 3", "seed = 4")))
    assert other.rows[0]["seed"] != c.rows[0]["seed"]
    argv = campaign_spec.fly_argv(c.rows[0])
    assert f"--mass-scale={c.rows[0]['mass_scale']}" in argv and "--estimator=truth" in argv


@pytest.mark.parametrize("change, line, words", [
    (("estimator = \"truth\"", "estimator = \"truth\"\nwindd = [1, 0, 0]"), 8, "unknown field 'windd'"),
    (("mission = \"square\"", "mission = \"nowhere.plan\""), 6, "mission 'nowhere.plan'"),
    (("\"lqi\"]", "\"pid\"]"), 10, "invalid choice: 'pid'"),
    (("controller = [\"nmpc-aero\", \"lqi\"]", "controller = []"), 10, "non-empty list"),
    (("samples = 2", "samples = 2\nsensors = { gaussian = [1, 2] }"), 14, "a distribution is one of"),
    (("mass_scale = { uniform = [0.9, 1.1] }", "mass_scale = { uniform = [1.1, 0.9] }"), 14, "low above high"),
    (("estimator = \"truth\"", "estimator = \"truth\"\nsensors = \"perfect\""), 8, "invalid choice: 'perfect'"),
    (("seed = 3", "seed = 3\nworkers = 4"), 4, "unknown key 'workers'"),
    (("[fixed]", "[fixd]"), 5, "unknown table or key 'fixd'"),
    (("estimator = \"truth\"", "estimator = \"truth\"\nseed = 5"), 8, "derived from [campaign] seed"),
])
def test_a_broken_spec_exits_2_with_its_line_before_any_flight(tmp_path, capsys, change, line, words):
    path = spec(tmp_path, GOOD.replace(*change))
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:{line}:" in err and words in err, err
    assert not out.exists()  # nothing flown, nothing written


def test_a_spec_that_is_not_toml_exits_2(tmp_path, capsys):
    path = spec(tmp_path, "[campaign\nseed = 1\n")
    assert main(["campaign", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "not TOML" in capsys.readouterr().err


def test_out_with_results_needs_resume(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / campaign.JOURNAL).write_text(json.dumps({"id": "x", "outcome": "ok"}) + "\n")
    assert main(["campaign", str(spec(tmp_path, GOOD)), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert (out / campaign.JOURNAL).read_text().count("\n") == 1  # kept


def test_summary_statistics():
    lo, hi = campaign_report.wilson(0, 20)
    assert lo == 0.0 and 0.15 < hi < 0.18  # Wilson's 0/20: [0, 0.161]
    d = campaign_report.describe(__import__("numpy").array([1.0, 2.0, 3.0, 4.0]))
    assert d["mean"] == 2.5 and d["worst"] == 4.0
    assert math.isclose(d["mean_hi"] - d["mean"], 3.182446 * 1.290994 / 2, rel_tol=1e-5)  # t(3) * s / sqrt(n)
    assert d["median_lo"] <= d["median"] <= d["median_hi"]


def _ray_worker_flying(seeds: set[int]) -> int | None:
    """The pid of a Ray worker whose simulator child flies one of `seeds` (other campaigns may be flying)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            if b"sitl.cli" not in argv or b"sim" not in argv:
                continue
            seed = int(argv[argv.index(b"--seed") + 1])
            parent = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            title = Path(f"/proc/{parent}/cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if seed in seeds and title.startswith(b"ray::"):
            return parent
    return None


def run_campaign(out: Path, *extra: str) -> subprocess.Popen:
    # SIGINT as a terminal's: a pytest started in the background (`pytest &`) has it ignored, and a
    # child would inherit that, so the Ctrl-C test would see no Ctrl-C
    return subprocess.Popen([sys.executable, "-m", "sitl.cli", "campaign", str(SMOKE), "--out", str(out),
                             "--workers", "2", *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "flights.parquet").to_pylist()


@pytest.mark.sitl
def test_smoke_campaign_survives_a_killed_worker_resumes_and_repeats(tmp_path, interrupted_smoke):
    first = tmp_path / "first"
    proc = run_campaign(first)
    deadline = time.monotonic() + 300
    killed = None
    seeds = {r["seed"] for r in campaign_spec.load(SMOKE).rows}
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        worker = _ray_worker_flying(seeds)
        if worker is not None:
            time.sleep(3.0)  # mid-flight
            os.kill(worker, signal.SIGKILL)
            killed = worker
        time.sleep(0.5)
    out, err = proc.communicate(timeout=900)
    assert killed is not None, "no flight was seen in the air"
    assert proc.returncode == 0, err[-3000:]
    first_rows = rows(first)
    assert len(first_rows) == 6 and all(r["outcome"] == "ok" for r in first_rows)
    assert max(r["attempts"] for r in first_rows) == 2  # the killed worker's flight, flown again
    assert "retried" in err
    for r in first_rows:  # the rows are the logs' figures, and every flight flew its hop
        figures = summary.summarize(first / r["log"])
        assert figures["rmse_m"] == r["rmse_m"] and figures["final_state"] == "landed"
        assert 0.0 < r["rmse_m"] < 0.5 and r["flight_time_s"] > 5.0
    assert (first / "index.html").read_text().count("<img") >= 4
    assert {s["controller"] for s in campaign_report.aggregate(first_rows, ())} == {"nmpc-aero", "lqi"}

    journal = (first / campaign.JOURNAL).read_text()
    resumed = run_campaign(first, "--resume")
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0 and "nothing to fly" in err
    assert (first / campaign.JOURNAL).read_text() == journal

    # A second campaign of the spec, flown apart from this one (interrupted by Ctrl-C and resumed: the
    # Ctrl-C test's), has the same rows: the same seed, however the flights were scheduled or lost
    second, _, resumed_code, resumed_err = interrupted_smoke
    assert resumed_code == 0, resumed_err[-3000:]
    ignore = set(campaign.WALL_CLOCK_FIELDS)
    same = [{k: v for k, v in r.items() if k not in ignore} for r in rows(second)]
    assert same == [{k: v for k, v in r.items() if k not in ignore} for r in first_rows]


@pytest.mark.sitl
def test_a_flight_over_its_timeout_is_retried_then_failed_with_its_reason(tmp_path):
    path = spec(tmp_path, f'[campaign]\nretries = 1\ntimeout_s = 3\n\n[fixed]\nmission = "{SMOKE.parent / "hop.plan"}"\n')
    (row,) = campaign_spec.load(path).rows
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "sitl.cli", "campaign", str(path), "--out", str(out),
                             "--workers", "1"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stderr[-2000:]
    (r,) = rows(out)
    assert r["outcome"] == "failed" and r["attempts"] == 2
    assert r["reason"] == "timed out after 3 s (after 2 attempts)"
    time.sleep(2.0)  # the cancelled workers' children get SIGTERM as their parent dies
    marks = (row["id"], f"--seed\0{row['seed']}\0")  # the autopilot's log path, the simulator's seed
    leftovers = [p for p in Path("/proc").iterdir() if p.name.isdigit() and any(_cmdline_has(p, m) for m in marks)]
    assert not leftovers, "a cancelled flight left its simulator or autopilot running"


def _cmdline_has(proc: Path, text: str) -> bool:
    try:
        return text.encode() in (proc / "cmdline").read_bytes()
    except OSError:
        return False


@pytest.fixture(scope="module")
def interrupted_smoke(tmp_path_factory):
    """The smoke campaign Ctrl-C'd once its first row is in, then resumed: (out, what the interrupted
    run left {returncode, err, flown, index}, the resumed run's exit code and stderr). The killed-worker
    test compares its rows with these: a second campaign of the same spec, flown once for both tests."""
    out = tmp_path_factory.mktemp("interrupted") / "out"
    proc = run_campaign(out)
    deadline = time.monotonic() + 600
    while not campaign.read_journal(out / campaign.JOURNAL) and time.monotonic() < deadline:
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    index = out / "index.html"
    interrupted = {"returncode": proc.returncode, "err": err, "flown": campaign.read_journal(out / campaign.JOURNAL),
                   "index": index.read_text() if index.exists() else ""}
    resumed = run_campaign(out, "--resume")
    _, resumed_err = resumed.communicate(timeout=900)
    return out, interrupted, resumed.returncode, resumed_err


@pytest.mark.sitl
def test_ctrl_c_keeps_the_flown_rows_reports_them_and_resume_flies_the_rest(interrupted_smoke):
    out, interrupted, resumed_code, err = interrupted_smoke
    assert interrupted["returncode"] == 130, interrupted["err"][-2000:]
    flown = interrupted["flown"]
    assert 1 <= len(flown) < 6 and "--resume flies the rest" in interrupted["err"]
    assert "partial" in interrupted["index"]
    assert resumed_code == 0, err[-2000:]
    assert len(rows(out)) == 6 and {r["id"]: r for r in rows(out) if r["id"] in flown}.keys() == flown.keys()
    assert all(campaign.read_journal(out / campaign.JOURNAL)[k] == v for k, v in flown.items())  # not reflown
