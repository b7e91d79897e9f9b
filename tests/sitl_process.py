"""`quadpilot sitl` as a pytest helper for the real-client tests (MAVSDK, MAVProxy, `quadpilot gcs`)."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from pathlib import Path

from sitl.launcher import claimed_instance

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def running_sitl(tmp_path: Path, first_instance: int, speed: str = "max", params: Path | None = None,
                 vehicles: int = 1):
    """Yield (instance, process) of a running `quadpilot sitl [--vehicles N]`; stop it (and its
    children) after. Vehicle k's log is sitl-<instance>-k.mcap (k > 1).

    `--speed max` runs lockstep as fast as the NMPC allows while armed (~10x real time here), and at
    real time while disarmed, where a client connects and talks in wall-clock time; the GCS link keeps
    wall-clock heartbeats and telemetry throughout, which is all a real client needs.
    """
    with claimed_instance(first_instance, vehicles) as instance:
        out = (tmp_path / f"sitl-{instance}.out").open("w")
        cmd = [sys.executable, "-m", "sitl.cli", "sitl", "--speed", speed, "--instance", str(instance),
               "--vehicles", str(vehicles),
               "--log", str(tmp_path / f"sitl-{instance}.mcap"), "--params", str(params or tmp_path / "params.json")]
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True)
        try:
            yield instance, proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # the launcher stops both children (SIGINT may be ignored in CI)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            out.close()


def against_sitl(tmp_path: Path, first_instance: int, client, **sitl_args):
    """Run `client(instance)` (a ground station's script) against a running `quadpilot sitl`; return
    (instance, what the client returned). The SITL's output is printed if the client fails, and the
    SITL must have survived it."""
    with running_sitl(tmp_path, first_instance, **sitl_args) as (instance, proc):
        try:
            result = client(instance)
        except BaseException:
            print(sitl_output(tmp_path, instance))
            raise
        assert proc.poll() is None, sitl_output(tmp_path, instance)
    return instance, result


def sitl_output(tmp_path: Path, instance: int) -> str:
    path = tmp_path / f"sitl-{instance}.out"
    return path.read_text()[-4000:] if path.exists() else ""


__all__ = ["ROOT", "against_sitl", "running_sitl", "sitl_output"]
