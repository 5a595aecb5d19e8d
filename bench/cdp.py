"""Headless Chromium driven over the DevTools protocol, in real time: open a page, run JS, take screenshots.

No virtual time budget: the rerun web viewer draws from requestAnimationFrame and streams over the
network, and a virtual clock leaves it blank. Used by the browser test and bench/viewer.py.
"""

import base64
import itertools
import json
import os
import shutil
import struct
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
MESA_EGL = "/usr/share/glvnd/egl_vendor.d/50_mesa.json"  # Debian: libegl-mesa0 with libgl1-mesa-dri


def find_chromium() -> str | None:
    """The path of a Chromium (or Chrome) executable, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def software_gl() -> str:
    """Chromium's --use-angle backend for drawing without a GPU: Mesa's llvmpipe where installed."""
    return "gl-egl" if os.path.exists(MESA_EGL) else "swiftshader"


class Browser:
    """One headless Chromium process with a DevTools port, and one page driven through its websocket."""

    def __init__(self, exe: str, port: int, width: int = 1600, height: int = 900):
        self.profile = tempfile.mkdtemp(prefix="imubus-chromium-")
        # Software rendering for WebGL: there is no GPU on a robot's companion computer or in CI. Mesa's
        # llvmpipe (through EGL) draws the rerun viewer about twice as fast as Chromium's own SwiftShader
        # (3 against 1.5 to 2 frames/s at 1280x720, 10 against 1.5 at 640x360, on two cores).
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
             "--disable-extensions", "--disable-background-networking", "--disable-sync",
             "--disable-component-update", "--metrics-recording-only", f"--use-angle={software_gl()}",
             # A page nobody looks at is throttled by default; this one is watched by the test.
             "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
             "--disable-backgrounding-occluded-windows",
             "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--window-size={width},{height}",
             f"--remote-debugging-port={port}", "--remote-debugging-address=127.0.0.1",
             f"--user-data-dir={self.profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.port, self._ids, self.ws = port, itertools.count(1), None

    def connect(self, timeout: float = 20.0) -> "Browser":
        """Attach to the first page once DevTools answers."""
        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError(f"Chromium's DevTools did not answer on port {self.port}")
            time.sleep(0.2)
        # legacy: the connection is kept open across calls, not used as a context manager.
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=timeout,
                          legacy=True)
        return self

    def call(self, method: str, timeout: float = 30.0, **params) -> dict:
        """One DevTools command; its result (events in between are skipped)."""
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str) -> None:
        """Navigate the page to url."""
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def eval(self, expression: str, timeout: float = 10.0):
        """The value of a JS expression (promises awaited)."""
        r = self.call("Runtime.evaluate", timeout=timeout, expression=expression, returnByValue=True,
                      awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"JS error: {r['exceptionDetails'].get('text')} "
                               f"{r['exceptionDetails'].get('exception', {}).get('description', '')}")
        return r.get("result", {}).get("value")

    def screenshot(self, path: str | Path) -> Path:
        """Save a PNG of the page."""
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def live_lag_s(self, timeout: float = 10.0) -> tuple[float, float] | None:
        """(s the newest data the viewer holds is behind now, s its time cursor is behind that); None before any."""
        # host_time is the wall clock of acquisition: now minus the last host_time loaded is how far behind live.
        timelines = viewer_timelines(bytes(self.eval(VIEWER_STATE_JS, timeout=timeout) or []))
        now = time.time_ns()
        host, sensor = timelines.get("host_time"), timelines.get("sensor_time")
        if not (host and host["last"] and sensor and sensor["cursor"] is not None):
            return None
        return (now - host["last"]) / 1e9, (sensor["last"] - sensor["cursor"]) / 1e9

    def memory_bytes(self) -> int:
        """Memory of the browser's processes, bytes: their proportional set sizes summed (shared pages count once)."""
        total = 0
        for pid in _descendants(self.proc.pid) + [self.proc.pid]:
            try:
                with open(f"/proc/{pid}/smaps_rollup") as f:
                    total += next(int(line.split()[1]) for line in f if line.startswith("Pss:")) * 1024
            except (OSError, StopIteration):
                pass
        return total

    def close(self) -> None:
        """End Chromium and remove its profile."""
        try:
            if self.ws is not None:
                self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            shutil.rmtree(self.profile, ignore_errors=True)


def _descendants(pid: int) -> list[int]:
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                children.setdefault(ppid, []).append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


# -- reading the rerun web viewer's own state -------------------------------------------------------
# window._handle.viewer_state() returns the viewer-control GetStateResponse (protobuf) of rerun 0.41.
# Only what says how live the view is gets read, by field number: field 3 is the open recording; in it,
# each field 2 is a timeline {1: {1: name}, 3: {1: first, 2: last time loaded}, 4: {1: time cursor}}.
VIEWER_STATE_JS = "window._handle ? Array.from(window._handle.viewer_state()) : null"


def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = b[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, i


def protobuf_fields(b: bytes) -> list[tuple[int, object]]:
    """(field number, value) pairs of one protobuf message, in order: varints, doubles, floats, bytes."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(b, i)
        elif wire == 1:
            value, i = struct.unpack_from("<d", b, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(b, i)
            value, i = b[i:i + n], i + n
        elif wire == 5:
            value, i = struct.unpack_from("<f", b, i)[0], i + 4
        else:
            raise ValueError(f"unknown protobuf wire type {wire}")
        out.append((number, value))
    return out


def viewer_timelines(state: bytes) -> dict[str, dict]:
    """{timeline: {"first": ns, "last": ns, "cursor": ns or None}} of the recording the viewer shows."""
    out = {}
    for number, recording in protobuf_fields(state):
        if number != 3 or not isinstance(recording, bytes):
            continue
        for n2, timeline in protobuf_fields(recording):
            if n2 != 2 or not isinstance(timeline, bytes):
                continue
            t = dict(protobuf_fields(timeline))
            if not isinstance(t.get(1), bytes) or not isinstance(t.get(3), bytes):
                continue
            name = dict(protobuf_fields(t[1])).get(1, b"").decode()
            loaded = dict(protobuf_fields(t[3]))
            cursor = dict(protobuf_fields(t[4])).get(1) if isinstance(t.get(4), bytes) else None
            out[name] = {"first": loaded.get(1), "last": loaded.get(2), "cursor": cursor}
    return out
