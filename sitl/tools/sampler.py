"""Where a process's wall time goes: a sampling profiler for `quadpilot bench sitl`.

With QUADPILOT_PROFILE=DIR in its environment, `quadpilot sim` and `quadpilot autopilot` look at
their own stack every PERIOD_S of wall time (an interval timer's SIGALRM, handled in the main thread
between two bytecodes) and file the moment under one category (physics, sensor models, MAVLink
encode/decode, socket wait, EKF, NMPC solve, the rest of the control tick, logging, bus, other); at
exit it writes DIR/<role>.json with the seconds per category. Sampling, not tracing, and no thread:
a sampling thread had to take the GIL from the main thread at every sample, and on two cores already
busy with the two polling processes that hand-over cost the loop a fifth of its speed. The signal
costs it about one percent. A signal that comes during a C call (the solver, a select()) is handled
when it returns or is interrupted, in the frame that made the call: the call's time is its caller's.

A sample is classified by the stack from the innermost frame outwards: waiting in select() or
sleep(), or polling in link.Waiter, is socket wait; anything under the log writer is logging (the
raw-frame tap included); otherwise the innermost frame of a file we know decides. Frames of numpy,
struct and the standard library pass their time to the caller that asked for them.
"""

from __future__ import annotations

import atexit
import json
import linecache
import os
import signal
import time
from pathlib import Path

ENV = "QUADPILOT_PROFILE"
PERIOD_S = 0.002

# (path fragment, functions or None for all) -> category, tried in order for each frame
_FILES = (
    ("sitl/vehicle/dynamics.py", None, "physics"),
    ("sitl/vehicle/sensors.py", None, "sensor models"),
    ("sitl/vehicle/sim.py", ("_make_messages", "_messages", "_send_sensors", "_int16", "_uint16"), "mavlink"),
    ("autopilot/estimation/", None, "ekf"),
    ("autopilot/control/solver.py", None, "nmpc solve"),
    ("autopilot/control/", None, "control tick"),
    ("autopilot/navigator", None, "control tick"),
    ("autopilot/commander", None, "control tick"),
    ("autopilot/mixer", None, "control tick"),
    ("autopilot/bus.py", None, "bus"),
    ("autopilot/mavlink/", None, "mavlink"),
    ("pymavlink/", None, "mavlink"),
)
_LOGGING = ("autopilot/logging/", "/mcap/", "/json/")
_WAITS = ("select(", "sleep(", ".wait(")
WAITER = ("autopilot/mavlink/link.py", "wait")  # link.Waiter.wait: polling for the peer is waiting for it too
_ENCODING = ("send", "actuator_message", "_make_messages", "_messages", "_send_sensors")
# the lockstep loop of each process: samples outside it (start-up, shut-down) are kept apart
LOOPS = {"sim": ("sitl/vehicle/sim.py", "run"), "autopilot": ("autopilot/loop.py", "run")}
# start-up inside a loop function: the simulator waiting for the autopilot to connect (seconds of
# accept() that would otherwise count as MAVLink decoding)
STARTUP = ("_await_autopilot",)
OUTSIDE = "outside the loop"


def classify(stack: list, loop: tuple[str, str] | None = None) -> str:
    """The category of one sample; stack is [(filename, function, line text)], innermost first."""
    files = [f.replace("\\", "/") for f, _, _ in stack]
    funcs = [fn for _, fn, _ in stack]
    if loop is not None and (not any(loop[0] in f and fn == loop[1] for f, fn in zip(files, funcs))
                             or any(fn in STARTUP for fn in funcs)):
        return OUTSIDE
    if stack and any(w in stack[0][2] for w in _WAITS) or any(
            WAITER[0] in f and fn == WAITER[1] for f, fn in zip(files, funcs)):
        return "socket wait"
    if any(part in f for f in files for part in _LOGGING):
        return "logging"
    for f, fn in zip(files, funcs):
        for part, only, category in _FILES:
            if part in f and (only is None or fn in only):
                if category == "mavlink":
                    return "mavlink encode" if any(e in funcs for e in _ENCODING) else "mavlink decode"
                return category
    return "other"


class Sampler:
    def __init__(self, role: str, out_dir: Path, period_s: float = PERIOD_S):
        self.role, self.out_dir, self.period_s = role, out_dir, period_s
        self.seconds: dict[str, float] = {}
        self.places: dict[str, float] = {}  # "category: innermost file:function" -> seconds, to look closer
        self._cache: dict[tuple, tuple[str, str]] = {}
        self._started = self._last = time.monotonic()

    def start(self) -> "Sampler":
        signal.signal(signal.SIGALRM, self._sample)
        signal.setitimer(signal.ITIMER_REAL, self.period_s, self.period_s)
        atexit.register(self.write)
        return self

    def _sample(self, _signum, frame) -> None:
        now = time.monotonic()
        if frame is None:
            return
        codes, f = [], frame
        while f is not None:
            codes.append(f.f_code)
            f = f.f_back
        key = (tuple(codes), frame.f_lineno)
        known = self._cache.get(key)
        if known is None:
            line = linecache.getline(frame.f_code.co_filename, frame.f_lineno or 0)
            stack = [(c.co_filename, c.co_name, line if i == 0 else "") for i, c in enumerate(codes)]
            category = classify(stack, LOOPS.get(self.role))
            place = f"{category}: {'/'.join(codes[0].co_filename.split('/')[-2:])}:{codes[0].co_name}"
            known = self._cache[key] = (category, place)
        category, place = known
        # each sample stands for the wall time since the last one
        self.seconds[category] = self.seconds.get(category, 0.0) + (now - self._last)
        self.places[place] = self.places.get(place, 0.0) + (now - self._last)
        self._last = now

    def write(self) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        data = {"role": self.role, "wall_s": time.monotonic() - self._started, "seconds": self.seconds,
                "places": dict(sorted(self.places.items(), key=lambda kv: -kv[1]))}
        tmp = self.out_dir / f".{self.role}.json.tmp"
        tmp.write_text(json.dumps(data))
        tmp.replace(self.out_dir / f"{self.role}.json")


def start_if_asked(role: str) -> Sampler | None:
    out = os.environ.get(ENV)
    return Sampler(role, Path(out)).start() if out else None
