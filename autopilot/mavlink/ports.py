"""The ports of one SITL instance, in one table: PX4 SITL's numbers plus the instance offset i,
so that several simulator/autopilot pairs (and their ground stations) run side by side.

The simulator listens on `sim` (TCP, PX4's default; the autopilot connects) or, over UDP, the
autopilot binds it and the simulator sends to it. The autopilot binds `gcs_bind` (ground stations' commands
arrive there; replies go to whoever spoke), and sends telemetry to `qgc` (QGroundControl, MAVProxy,
`quadpilot gcs`) and `api` (MAVSDK, `quadpilot fly`). Everything is on the loopback interface.
"""

from __future__ import annotations

from dataclasses import dataclass

HOST = "127.0.0.1"
SIM, GCS_BIND, QGC, API = 4560, 18570, 14550, 14540  # instance 0, as PX4 SITL


@dataclass(frozen=True)
class Ports:
    instance: int
    sim: int
    gcs_bind: int
    qgc: int
    api: int

    @property
    def sim_address(self) -> tuple[str, int]:
        return HOST, self.sim

    @property
    def sim_endpoint(self) -> str:
        """PX4's default simulator link: TCP to the simulator listening on 4560+i."""
        return f"tcp:{HOST}:{self.sim}"

    @property
    def gcs_bind_address(self) -> tuple[str, int]:
        return HOST, self.gcs_bind

    @property
    def qgc_address(self) -> tuple[str, int]:
        return HOST, self.qgc

    @property
    def api_address(self) -> tuple[str, int]:
        return HOST, self.api

    @property
    def gcs_targets(self) -> tuple[tuple[str, int], ...]:
        """Where the autopilot sends telemetry by default: both ground-station ports."""
        return self.qgc_address, self.api_address

    @property
    def all(self) -> tuple[int, ...]:
        return self.sim, self.gcs_bind, self.qgc, self.api


def ports(instance: int = 0) -> Ports:
    if instance < 0:
        raise ValueError(f"a SITL instance is 0 or more, not {instance}")
    return Ports(instance, SIM + instance, GCS_BIND + instance, QGC + instance, API + instance)
