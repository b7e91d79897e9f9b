"""Headless Debian Chromium driven over the DevTools protocol, for tests of the review's page:
load a file, collect every JavaScript exception, console error and request it makes, evaluate an expression, take a
screenshot. `.ci/run` installs the package; `find_chromium()` is None where it is missing."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from websockets.sync.client import connect

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
         "--disable-component-update", "--disable-sync", "--remote-debugging-address=127.0.0.1"]


def find_chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass
class Rendered:
    errors: list[str] = field(default_factory=list)  # uncaught exceptions and console errors
    requests: list[str] = field(default_factory=list)  # URLs fetched from elsewhere than the file itself
    value: object = None  # the evaluated expression's value
    screenshot: bytes = b""  # PNG


class _Session:
    def __init__(self, ws):
        self.ws = ws
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, timeout: float = 60.0, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]
            self.events.append(msg)

    def wait_for(self, method: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == method for e in self.events):
            self.events.append(json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic()))))


def render(page: Path, expression: str, width: int = 1250, height: int = 3000, settle_s: float = 2.0) -> Rendered:
    """Open `page` in a fresh headless Chromium, evaluate `expression` once it has loaded and
    settled, and screenshot the viewport."""
    # Chromium's helper processes can still be writing into the profile when the browser has exited
    # and the folder is removed: what they leave is only a temporary profile, so it is not an error
    with tempfile.TemporaryDirectory(prefix="chromium-", ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen([find_chromium(), *FLAGS, "--remote-debugging-port=0", f"--user-data-dir={profile}",
                                 f"--window-size={width},{height}", "about:blank"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port_file = Path(profile) / "DevToolsActivePort"
            deadline = time.monotonic() + 30
            while not port_file.exists() or not port_file.read_text().strip():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("chromium did not start its DevTools server")
                time.sleep(0.1)
            port = int(port_file.read_text().split()[0])
            targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
            url = next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"]
            with connect(url, max_size=None, open_timeout=20) as ws:
                s = _Session(ws)
                for domain in ("Runtime", "Log", "Page", "Network"):
                    s.call(f"{domain}.enable")
                s.call("Page.navigate", url=page.resolve().as_uri())
                s.wait_for("Page.loadEventFired", timeout=60)
                time.sleep(settle_s)
                out = Rendered()
                result = s.call("Runtime.evaluate", expression=expression, returnByValue=True)
                out.value = result["result"].get("value")
                if "exceptionDetails" in result:
                    out.errors.append(f"evaluating the check: {result['exceptionDetails']}")
                out.screenshot = base64.b64decode(s.call("Page.captureScreenshot", format="png")["data"])
                for e in s.events:
                    if e.get("method") == "Runtime.exceptionThrown":
                        out.errors.append(e["params"]["exceptionDetails"].get("exception", {}).get("description", "")
                                          or e["params"]["exceptionDetails"]["text"])
                    elif e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] == "error":
                        out.errors.append(" ".join(str(a.get("value", a.get("description"))) for a in e["params"]["args"]))
                    elif e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error":
                        out.errors.append(e["params"]["entry"]["text"])
                    elif e.get("method") == "Network.requestWillBeSent":
                        url = e["params"]["request"]["url"]
                        if url != page.resolve().as_uri() and not url.startswith(("data:", "blob:")):
                            out.requests.append(url)
                return out
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
