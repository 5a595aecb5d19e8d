"""viz: the mapping from imubus batches to rerun, read back from a .rrd file."""

import json
import time
import urllib.request

import numpy as np
import pytest
import rerun as rr

from imubus_contract import frames
from imubus_contract.messages import GYRO_Z_ABSENT, Kind, empty
from imubus_viz import layout, rrd
from imubus_viz.service import viewer_url
from imubus_viz.to_rerun import RAW_CHANNELS, RerunMapper, format_status, quat_xyzw
from imubus_viz.webproxy import WebViewerProxy, content_security_policy


T0 = 1_700_000_000_000_000_000


def _header(batch, start=0):
    n = len(batch)
    batch["seq"] = np.arange(start, start + n)
    batch["t_sensor_ns"] = (np.arange(start, start + n) * 10_000_000).astype(np.int64)
    batch["t_host_ns"] = T0 + batch["t_sensor_ns"]
    return batch


def _attitude(n, roll_deg=10.0, pitch_deg=-20.0):
    b = _header(empty(Kind.ATTITUDE, n))
    roll, pitch = np.radians(roll_deg), np.radians(pitch_deg)
    b["q"] = frames.quat_from_roll_pitch(np.full(n, roll), np.full(n, pitch))
    b["rest"] = frames.up_from_quat(b["q"])
    b["axz"] = np.arctan2(b["rest"][:, 0], b["rest"][:, 2])
    b["ayz"] = np.arctan2(b["rest"][:, 1], b["rest"][:, 2])
    b["roll"], b["pitch"] = roll, pitch
    return b


def _record(tmp_path, fill) -> str:
    path = str(tmp_path / "t.rrd")
    rec = rr.RecordingStream("imubus-test", make_default=False)
    rec.set_sinks(rr.FileSink(path))
    fill(RerunMapper(rec))
    rec.flush()
    rec.disconnect()
    return path


def test_raw_and_calibrated_one_row_per_sample(tmp_path):
    raw = _header(empty(Kind.RAW, 7))
    raw["counts"] = np.arange(7)[:, None] * 10 + np.arange(6)
    cal = _header(empty(Kind.CALIBRATED, 4))
    cal["acc"] = [0.0, 0.0, 9.81]
    cal["gyro"] = [[0.1, 0.2, 0.3]] * 4

    def fill(m):
        assert m.raw(raw[:3]) == 3
        assert m.raw(raw[3:]) == 4
        assert m.calibrated(cal) == 4

    path = _record(tmp_path, fill)
    assert rrd.is_complete(path)
    s = rrd.summary(path)
    assert s["raw"] == 7 and s["calibrated/acc"] == 4 and s["calibrated/gyro"] == 4
    assert rrd.column(path, "raw", "Scalars:scalars") == [[10 * i + c for c in range(6)] for i in range(7)]
    assert rrd.column(path, "raw", "SeriesLines:names", static=True) == [list(RAW_CHANNELS)]
    assert rrd.column(path, "calibrated/acc", "Scalars:scalars") == [[0.0, 0.0, 9.81]] * 4
    assert rrd.column(path, "calibrated/gyro", "SeriesLines:names", static=True) == [["x", "y", "z"]]


def test_gyro_z_absent_skips_z(tmp_path):
    raw = _header(empty(Kind.RAW, 5))
    raw["flags"] = GYRO_Z_ABSENT
    cal = _header(empty(Kind.CALIBRATED, 5))
    cal["flags"] = GYRO_Z_ABSENT
    path = _record(tmp_path, lambda m: (m.raw(raw), m.calibrated(cal)))
    s = rrd.summary(path)
    assert [len(row) for row in rrd.column(path, "raw", "Scalars:scalars")] == [5] * 5
    assert rrd.column(path, "raw", "SeriesLines:names", static=True) == [list(RAW_CHANNELS[:5])]
    assert [len(row) for row in rrd.column(path, "calibrated/gyro", "Scalars:scalars")] == [2] * 5
    assert rrd.column(path, "calibrated/gyro", "SeriesLines:names", static=True) == [["x", "y"]]
    assert s["calibrated/acc"] == 5


def test_attitude_quaternion_is_xyzw_and_angles_in_degrees(tmp_path):
    att = _attitude(6)
    att["q"][0] = np.nan  # an unusable sample is skipped, not drawn

    def fill(m):
        assert m.attitude("seed", att) == (5, 1)
        assert m.attitude("mahony", _attitude(3, 0.0, 5.0)) == (3, 0)
        assert m.algorithms == {"seed", "mahony"}

    path = _record(tmp_path, fill)
    s = rrd.summary(path)
    assert s["attitude/seed/pose"] == 5 and "attitude/seed/pose/up" not in s  # the arrow rides in the pose's chunk
    assert len(rrd.column(path, "attitude/seed/pose", "Arrows3D:vectors")) == 5
    assert s["attitude/seed/pose/box"] == 0  # static body
    assert s["attitude/mahony/pose"] == 3
    assert s["attitude/seed/angles"] == 5
    assert rrd.column(path, "attitude/seed/angles", "SeriesLines:names", static=True) == \
        [["roll", "pitch", "axz", "ayz"]]
    q = np.array(rrd.column(path, "attitude/seed/pose", "Transform3D:quaternion"))[:, 0, :]
    w, x, y, z = att["q"][1]
    assert np.allclose(q, [x, y, z, w], atol=1e-6)
    assert abs(w) > 0.9 and not np.isclose(w, x)  # the check tells the orders apart
    angles = np.array(rrd.column(path, "attitude/seed/angles", "Scalars:scalars"))
    assert np.allclose(angles[:, 0], 10.0) and np.allclose(angles[:, 1], -20.0)


def test_truth_pose_up_and_angles(tmp_path):
    tr = _header(empty(Kind.TRUTH, 4))
    tr["q"] = frames.quat_from_roll_pitch(np.full(4, 0.3), np.full(4, 0.1))
    tr["up"] = frames.up_from_quat(tr["q"])
    path = _record(tmp_path, lambda m: m.truth(tr))
    s = rrd.summary(path)
    assert s["truth/pose"] == 4 and s["truth/pose/box"] == 0
    up = np.array(rrd.column(path, "truth/pose", "Arrows3D:vectors"))[:, 0, :]
    assert np.allclose(up, tr["up"], atol=1e-6)
    angles = np.array(rrd.column(path, "truth/angles", "Scalars:scalars"))
    assert np.allclose(angles, np.degrees([0.3, 0.1]))
    q = np.array(rrd.column(path, "truth/pose", "Transform3D:quaternion"))[:, 0, :]
    assert np.allclose(q, quat_xyzw(tr["q"]), atol=1e-6)


def test_status_text_and_latency(tmp_path):
    report = {"service": "fuse", "state": "running", "uptime_s": 3.2, "time_ns": T0,
              "counters": {"attitude_samples": 300, "dropped_decode": 1}, "rates_hz": {"attitude_samples": 100.0},
              "latency_ms": {"p50": 1.5, "p99": 4.0, "n": 300}}

    def fill(m):
        m.status("fuse", report)
        m.status("acquire", {"service": "acquire", "state": "starting", "time_ns": T0})

    path = _record(tmp_path, fill)
    s = rrd.summary(path)
    assert s["status/fuse"] == 1 and s["status/acquire"] == 1
    assert s["status/fuse/latency_ms"] == 1
    assert "status/acquire/latency_ms" not in s
    (text,) = rrd.column(path, "status/fuse", "TextLog:text")
    assert text == [format_status(report)]
    assert "attitude_samples=300 (100/s)" in text[0] and "p99 4.00 ms" in text[0]
    assert rrd.column(path, "status/fuse", "TextLog:level") == [["WARN"]]  # it reported a drop
    assert rrd.column(path, "status/fuse/latency_ms", "Scalars:scalars") == [[1.5, 4.0]]


def test_timelines(tmp_path):
    raw = _header(empty(Kind.RAW, 3))
    path = _record(tmp_path, lambda m: m.raw(raw))
    chunk = next(c for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/raw")
    assert set(chunk.timeline_names) == {"sensor_time", "host_time"}
    batch = chunk.to_record_batch()
    assert [t.value for t in batch.column("sensor_time")] == [0, 10_000_000, 20_000_000]
    assert batch.column("host_time")[0].value == T0


def test_layout_grows_with_streams():
    assert layout.blueprint() is not None
    bp = layout.blueprint(["seed", "vqf"], has_truth=True)
    rec = rr.RecordingStream("imubus-test", make_default=False)
    rec.send_blueprint(bp)  # a blueprint rerun accepts


def test_every_plot_scrolls_with_the_time_cursor():
    import rerun.blueprint as rrb

    def walk(c):
        for x in getattr(c, "contents", None) or []:
            yield x
            yield from walk(x)

    plots = [v for v in walk(layout.blueprint(["seed"], has_truth=True, window_s=7.0).root_container)
             if isinstance(v, rrb.TimeSeriesView)]
    assert len(plots) == 6  # seed and truth angles, raw, acc, gyro, latency
    for v in plots:
        text = repr(v.properties["VisibleTimeRanges"])  # the last 7 s up to the cursor, on both timelines
        assert text.count("'start': -7000000000") == 2 and text.count("'end': 0") == 2, text
        assert "'timeline': 'sensor_time'" in text and "'timeline': 'host_time'" in text


def test_viewer_url():
    assert viewer_url(9090, "rerun+http://127.0.0.1:9876/proxy") == \
        "http://127.0.0.1:9090/?url=rerun%2Bhttp://127.0.0.1:9876/proxy"


def test_web_proxy_adds_policy_and_forwards():
    import http.server
    import threading

    class Upstream(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = json.dumps({"path": self.path}).encode()
            self.send_response(200 if self.path.startswith("/ok") else 404)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    up = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Upstream)
    threading.Thread(target=up.serve_forever, daemon=True).start()
    proxy = WebViewerProxy("127.0.0.1", 0, up.server_address[1], grpc_port=9876).start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{proxy.port}/ok?x=1", timeout=5) as r:
            assert r.status == 200 and json.load(r) == {"path": "/ok?x=1"}
            csp = r.headers["Content-Security-Policy"]
        assert csp == content_security_policy(9876)
        assert "connect-src 'self' data: blob: http://*:9876 https://*:9876" in csp
        assert "googleapis" not in csp and "rerun.io" not in csp
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"http://127.0.0.1:{proxy.port}/missing", timeout=5)
        assert e.value.code == 404
    finally:
        proxy.close()
        up.shutdown()
        up.server_close()


def test_liveliness_marks_a_service_gone_whatever_its_last_status(tmp_path):
    now = time.time_ns()  # the liveliness lines are stamped now: the reports too, to keep one order
    running = {"service": "fuse", "state": "running", "time_ns": now, "counters": {"samples": 10}}

    def fill(m):
        m.liveliness("fuse", True)
        m.status("fuse", running)
        m.liveliness("fuse", False)  # killed: no final report
        m.status("fuse", {**running, "time_ns": time.time_ns()})  # one still on its way
        m.liveliness("fuse", True)
        m.liveliness("calibrate", True)
        m.status("calibrate", {"service": "calibrate", "state": "stopped", "time_ns": time.time_ns()})
        m.liveliness("calibrate", False)  # a clean exit

    path = _record(tmp_path, fill)
    texts = [t[0] for t in rrd.column(path, "status/fuse", "TextLog:text")]
    levels = [lv[0] for lv in rrd.column(path, "status/fuse", "TextLog:level")]
    assert texts[0].startswith("fuse alive") and texts[1] == format_status(running)
    assert texts[2].startswith("fuse gone: its liveliness token is withdrawn") and levels[2] == "ERROR"
    assert texts[3].endswith("(gone: no liveliness token)") and levels[3] == "WARN"
    assert texts[4].startswith("fuse back") and levels[4] == "INFO"
    calibrate = [t[0] for t in rrd.column(path, "status/calibrate", "TextLog:text")]
    assert calibrate[-1] == "calibrate stopped: its liveliness token is withdrawn"
