"""The rerun web viewer in a real browser (headless Chromium, driven in real time over DevTools): opened
late on a 1 kHz pipeline, it shows data within 2 s of live within 20 s of starting (the clock starts
once its WebAssembly is compiled and the app runs: that cost is the browser's, whatever the data).

How live the view is comes from the viewer itself: its viewer-control state names, for the recording
it shows, the last time loaded on each timeline and where its time cursor is (bench/cdp.py).

Opened 30 s late, the viewer's server already holds its whole default history (10 s), so a later
viewer gets no more to take in. The screenshot is kept in the test's tmp_path.
"""

import select
import subprocess
import sys
import time

import pytest

from conftest import free_port, load_bench, stop_service


cdp = load_bench("cdp")

CHROMIUM = cdp.find_chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium (Debian: apt-get install chromium)")
pytest.importorskip("websockets")

LATE_S = 30.0  # the viewer is opened this long after the pipeline started
LOAD_S = 40.0  # compiling the viewer's WebAssembly (no cache in a fresh profile) may take this long
WITHIN_S = 20.0  # once started, the viewer must be live this soon
LIVE_S = 2.0


def _viewer_url(proc, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if select.select([proc.stdout], [], [], 0.2)[0]:
            line = proc.stdout.readline()
            if "open http://" in line:
                return line.split()[1]
    pytest.fail(f"no viewer address from imubus up (exit {proc.poll()})")


@pytest.mark.timeout(180)  # 30 s late, up to 40 s to load and 20 s to be live, 30 s to stop
def test_a_late_browser_is_live_within_20_s(tmp_path):
    web, grpc = free_port(), free_port()
    up = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--source", "sim", "--rate", "1000", "--viz", "web",
                           "--web-port", str(web), "--grpc-port", str(grpc), "--zenoh-port", str(free_port()),
                           "--print-period", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started = time.monotonic()
    browser = None
    shot = tmp_path / "viewer.png"
    seen = []
    try:
        url = _viewer_url(up, 30)
        browser = cdp.Browser(CHROMIUM, free_port(), 1280, 720).connect()  # started early, opened late
        time.sleep(max(0.0, LATE_S - (time.monotonic() - started)))
        browser.open(url)
        loading = time.monotonic()
        while browser.eval("window._handle !== undefined", timeout=LOAD_S) is not True:
            assert time.monotonic() - loading < LOAD_S, "the web viewer did not start"
            time.sleep(0.2)
        opened = time.monotonic()
        print(f"viewer started {opened - loading:.1f} s after the page was opened")
        live = None
        while time.monotonic() - opened < WITHIN_S and live is None:
            try:
                lag = browser.live_lag_s(timeout=max(0.5, WITHIN_S - (time.monotonic() - opened)))
            except TimeoutError:  # the page is too busy to answer: not live yet
                seen.append((round(time.monotonic() - opened, 1), "busy"))
                continue
            if lag is not None:
                behind_s, cursor_lag_s = lag  # the cursor follows the newest data
                seen.append((round(time.monotonic() - opened, 1), round(behind_s, 2), round(cursor_lag_s, 2)))
                if behind_s < LIVE_S and cursor_lag_s < LIVE_S:
                    live = time.monotonic() - opened
            time.sleep(0.5)
        print(f"live after {live} s; (s after opening, s behind live, cursor lag s): {seen}")
        try:
            browser.screenshot(shot)
            print(f"viewer screenshot: {shot}")
        except TimeoutError:
            print("viewer screenshot: the page did not answer")
    finally:
        if browser is not None:
            browser.close()
        rc, _, err = stop_service(up, timeout=30)
    assert live is not None, f"not live within {WITHIN_S:g} s; (s after opening, s behind live, cursor lag s): {seen}"
    assert rc == 0, err[-3000:]
    assert shot.exists() and shot.stat().st_size > 10_000  # a drawn page, kept as the test's artifact
