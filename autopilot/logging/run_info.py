"""What a flight log records about its run: version, source revision, and the files it flew with.

`run_metadata()` goes into the log's "quadpilot" metadata record beside the run's own settings
(controller, seed, ...); `attach_run_files` stores the parameter set and the mission file as
attachments, so that a log alone says what produced it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Mapping

import autopilot

_REPO = Path(autopilot.__file__).resolve().parents[1]
_PACKAGES = ("numpy", "casadi", "pymavlink", "mcap")
MEDIA_TYPES = {".plan": "application/json", ".json": "application/json", ".waypoints": "text/plain",
               ".txt": "text/plain"}


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def git_revision(repo: Path = _REPO) -> tuple[str, bool] | None:
    """(commit, has uncommitted changes) of the checkout the code runs from; None if it is not one
    (an installed wheel) or git is missing. Runs git twice, once per flight, at start-up."""
    if not (repo / ".git").exists():
        return None
    try:
        rev = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        status = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip(), bool(status.stdout.strip())


def run_metadata() -> dict[str, str]:
    """Versions of quadpilot, Python and the packages the flight depends on, and the git revision."""
    meta = {"quadpilot_version": autopilot.__version__, "python": platform.python_version(),
            "platform": platform.platform()}
    meta.update({f"{p}_version": _version(p) for p in _PACKAGES})
    rev = git_revision()
    if rev is not None:
        meta["git_revision"], dirty = rev
        meta["git_dirty"] = str(dirty).lower()
    return meta


def _plain(obj: Any) -> Any:
    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj


def attach_missions(flight_log: Any, bus: Any) -> None:
    """Store each mission accepted in flight (`/mission/uploaded`) as an attachment of the log."""
    def store(_topic: str, msg: Any) -> None:
        flight_log.add_attachment(f"mission-{len(msg.items)}-items.json",
                                  json.dumps([dataclasses.asdict(it) for it in msg.items]).encode(),
                                  "application/json")
    bus.subscribe("/mission/uploaded", store)


def attach_run_files(flight_log: Any, parameters: Mapping[str, Any], mission_file: str | None = None) -> None:
    """Attach `parameters` (name -> dataclass or JSON-able value) as parameters.json and, if given
    and readable, the mission file under its own name. A mission file that cannot be read is noted
    in the parameters rather than stopping the flight."""
    params = {k: _plain(v) for k, v in parameters.items()}
    mission = None
    if mission_file:
        try:
            mission = Path(mission_file).read_bytes()
        except OSError as exc:
            params["mission_file_error"] = f"{mission_file}: {exc.strerror or exc}"
    flight_log.add_attachment("parameters.json", json.dumps(params, indent=1, default=str).encode(),
                              "application/json")
    if mission is not None:
        name = os.path.basename(mission_file)
        flight_log.add_attachment(name, mission, MEDIA_TYPES.get(Path(name).suffix, "application/octet-stream"))


def start_log(path: str, bus: Any, projection: Any, metadata: Mapping[str, str], run_files: Mapping[str, Any],
              mission_file: str | None = None):
    """Open the flight's MCAP log and record `bus` into it: every topic, the Foxglove topics, the
    missions flown, this run's metadata (with run_metadata()) and files. Returns (log, Foxglove adapter)."""
    from autopilot.logging.flight_log import FlightLog
    from autopilot.logging.foxglove import FoxgloveAdapter

    flight_log = FlightLog(path, {**run_metadata(), **metadata})
    flight_log.attach(bus)
    adapter = FoxgloveAdapter(flight_log, projection)
    adapter.attach(bus)
    attach_missions(flight_log, bus)
    attach_run_files(flight_log, run_files, mission_file)
    return flight_log, adapter

