"""The events of a flight, read back from its log, in time order: what the review's timeline shows and
marks on every plot.

Kinds: `mode` (a PX4 mode change, from /vehicle/status), `failsafe` and `message` (the autopilot's
/events, and STATUSTEXT received on a link, both on /log), `fallback` (a run of control ticks not
flown on the NMPC's solution, from `summary.figures`), `rejected` (estimator measurements over the
gate, one event per run of rejections of a sensor less than REJECT_GAP_S apart).
"""

from __future__ import annotations

from dataclasses import dataclass

from autopilot.logging.foxglove import LOG_LEVELS
from autopilot.logging.reader import Log

KINDS = ("mode", "failsafe", "fallback", "rejected", "message")
REJECT_GAP_S = 0.5
# Kinds drawn as a vertical line on every time plot; rejections can be many, so they stay on the timeline.
MARKED = frozenset({"mode", "failsafe", "fallback"})


@dataclass(frozen=True)
class FlightEvent:
    t: float
    kind: str  # one of KINDS
    level: str  # info, warning, error
    text: str


def _log_lines(log: Log) -> list[FlightEvent]:
    """/events and received STATUSTEXT, from /log (which carries both), or /events in logs without it."""
    out = []
    if log.topics.get("/log"):
        for m in log.topics["/log"]:
            level = LOG_LEVELS[m["level"]].lower() if 0 <= m["level"] < len(LOG_LEVELS) else "info"
            text = m["message"] if m["name"] == "autopilot" else f"{m['name']}: {m['message']}"
            t = m["timestamp"]["sec"] + m["timestamp"]["nsec"] * 1e-9
            out.append(FlightEvent(t, "failsafe" if "failsafe" in text.lower() else "message", level, text))
    else:
        for m in log.topics.get("/events", []):
            kind = "failsafe" if "failsafe" in m["text"].lower() else "message"
            out.append(FlightEvent(m["t"], kind, m["level"], m["text"]))
    return out


def _modes(log: Log) -> list[FlightEvent]:
    out, last = [], None
    for m in log.topics.get("/vehicle/status", []):
        if m["mode"] != last:
            armed = "armed" if m["armed"] else "disarmed"
            out.append(FlightEvent(m["t"], "mode", "info", f"mode {m['mode']} ({m['state']}, {armed})"))
            last = m["mode"]
    return out


def _rejections(log: Log) -> list[FlightEvent]:
    out, runs = [], {}  # sensor -> [first t, last t, count]
    for m in log.topics.get("/estimator/rejected", []):
        run = runs.get(m["sensor"])
        if run is not None and m["t"] - run[1] <= REJECT_GAP_S:
            run[1], run[2] = m["t"], run[2] + 1
            continue
        if run is not None:
            out.append(_rejected(m["sensor"], *run))
        runs[m["sensor"]] = [m["t"], m["t"], 1]
    out += [_rejected(sensor, *run) for sensor, run in runs.items()]
    return out


def _rejected(sensor: str, t0: float, t1: float, n: int) -> FlightEvent:
    span = f" over {t1 - t0:.2f} s" if n > 1 else ""
    return FlightEvent(t0, "rejected", "warning", f"{sensor}: {n} measurement{'s' * (n > 1)} rejected{span}")


def flight_events(log: Log, figures: dict) -> list[FlightEvent]:
    """Every event of the flight in `log`, sorted by time; `figures` is its `summary.figures`."""
    events = _log_lines(log) + _modes(log) + _rejections(log)
    events += [FlightEvent(f["t"], "fallback", "warning", f"{f['controller']} flew ({f['status']})")
               for f in figures.get("fallbacks", [])]
    return sorted(events, key=lambda e: (e.t, KINDS.index(e.kind)))
