"""viz service over a real Zenoh session on loopback: save mode writes an .rrd, web mode serves a viewer."""

import json
import select
import time
import urllib.request

import numpy as np

from imubus_contract import codec, frames, keys
from imubus_contract.messages import GYRO_Z_ABSENT, RESTART, Kind, empty
from imubus_viz import rrd

import rerun as rr

from conftest import EXTERNAL_FUSE, free_port, start_script, start_service, stop_service, wait_until

DEV = "vizt"


def _batches(n=20):
    t = np.arange(n, dtype=np.int64) * 10_000_000
    out = {}
    for kind in Kind:
        b = empty(kind, n)
        b["seq"], b["t_sensor_ns"], b["t_host_ns"] = np.arange(n), t, time.time_ns()
        out[kind] = b
    out[Kind.RAW]["counts"] = 512
    out[Kind.RAW]["flags"] = GYRO_Z_ABSENT
    out[Kind.CALIBRATED]["acc"] = [0, 0, 9.81]
    out[Kind.CALIBRATED]["flags"] = GYRO_Z_ABSENT
    q = frames.quat_from_roll_pitch(np.full(n, 0.2), np.full(n, -0.1))
    out[Kind.ATTITUDE]["q"], out[Kind.ATTITUDE]["rest"] = q, frames.up_from_quat(q)
    out[Kind.TRUTH]["q"], out[Kind.TRUTH]["up"] = q, frames.up_from_quat(q)
    return out


def _latest_status(session):
    """A function returning the viz service's latest status report (or None)."""
    got = {}
    sub = session.declare_subscriber(keys.status(DEV, "viz"),
                                     lambda s: got.update(report=json.loads(s.payload.to_bytes())))
    return sub, lambda: got.get("report")


def test_save_mode_writes_every_stream_and_counts_bad_payloads(rendezvous, tmp_path):
    path = tmp_path / "viz.rrd"
    proc = start_service("imubus_viz", ["--mode", "save", "--rrd", str(path), "--status-period", "0.2",
                                        *rendezvous.service_args(DEV)])
    s = rendezvous.session
    sub, status = _latest_status(s)
    try:
        pubs = {k: s.declare_publisher(key) for k, key in [
            ("raw", keys.raw(DEV)), ("calibrated", keys.calibrated(DEV)), ("attitude", keys.attitude(DEV, "seed")),
            ("truth", keys.truth(DEV)), ("status", keys.status(DEV, "fuse"))]}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()) or proc.poll() is not None,
                   timeout=20, what="viz subscribed")
        assert proc.poll() is None, proc.stderr.read()
        b = _batches()
        pubs["raw"].put(codec.encode(Kind.RAW, b[Kind.RAW]))
        pubs["calibrated"].put(codec.encode(Kind.CALIBRATED, b[Kind.CALIBRATED]))
        pubs["attitude"].put(codec.encode(Kind.ATTITUDE, b[Kind.ATTITUDE]))
        pubs["truth"].put(codec.encode(Kind.TRUTH, b[Kind.TRUTH]))
        pubs["attitude"].put(b"IMUB garbage")  # malformed: counted, never fatal
        pubs["status"].put("{not json")
        pubs["status"].put(json.dumps({"service": "fuse", "state": "running", "time_ns": time.time_ns(),
                                       "counters": {"attitude_samples": 20},
                                       "latency_ms": {"p50": 1.0, "p99": 2.0, "n": 20}}))

        def done():
            r = status()
            c = (r or {}).get("counters", {})
            return c.get("truth_samples") == 20 and c.get("dropped_decode") == 1 and c.get("status_reports", 0) >= 1 \
                and c.get("dropped_bad_json") == 1 and r
        report = wait_until(done, timeout=15, what="viz counting every sample")
        c = report["counters"]
        assert c["raw_samples"] == c["calibrated_samples"] == c["attitude_samples"] == 20
        assert report["detail"]["mode"] == "save"
    finally:
        sub.undeclare()
        t0 = time.monotonic()
        rc, out, err = stop_service(proc, timeout=10)
        stop_s = time.monotonic() - t0
    assert rc == 0, err[-3000:]
    assert stop_s < 5, f"took {stop_s:.1f} s to stop"
    assert "dropped (decode" in err
    assert rrd.is_complete(path)
    summary = rrd.summary(path)
    assert summary["raw"] == 20 and summary["calibrated/acc"] == 20 and summary["calibrated/gyro"] == 20
    assert rrd.column(path, "calibrated/gyro", "SeriesLines:names", static=True) == [["x", "y"]]  # no gyro z
    assert summary["attitude/seed/pose"] == 20 and summary["attitude/seed/angles"] == 20
    assert summary["truth/pose"] == 20 and summary["truth/angles"] == 20
    assert summary["status/fuse"] >= 1 and summary["status/fuse/latency_ms"] >= 1
    assert summary.get("status/viz", 0) >= 1  # its own health, too


def _read_line(proc, needle: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if needle in line:
                return line
    raise AssertionError(f"no line with {needle!r} on stdout; exit {proc.poll()}")


def test_web_mode_serves_the_viewer_offline(rendezvous):
    web, grpc = free_port(), free_port()
    proc = start_service("imubus_viz", ["--mode", "web", "--web-port", str(web), "--grpc-port", str(grpc),
                                        "--bind", "127.0.0.1", *rendezvous.service_args(DEV)])
    try:
        line = _read_line(proc, "open http://", timeout=20)
        url = line.split()[1]
        assert url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy", line
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200
            page = r.read()
            csp = r.headers["Content-Security-Policy"]
        assert b"re_viewer.js" in page
        # The page names Google fonts; the policy keeps the browser from fetching them or posting analytics.
        assert "googleapis" not in csp and "rerun.io" not in csp and f":{grpc}" in csp
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/re_viewer.js", timeout=10) as r:
            assert r.status == 200 and len(r.read()) > 1000
    finally:
        t0 = time.monotonic()
        rc, out, err = stop_service(proc, timeout=10)
        stop_s = time.monotonic() - t0
    assert rc == 0, err[-3000:]
    assert stop_s < 5, f"took {stop_s:.1f} s to stop"


def test_spawn_without_display_falls_back_to_web(rendezvous, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    web, grpc = free_port(), free_port()
    proc = start_service("imubus_viz", ["--mode", "spawn", "--web-port", str(web), "--grpc-port", str(grpc),
                                        "--bind", "127.0.0.1", *rendezvous.service_args(DEV)])
    try:
        assert "serving the web viewer instead" in _read_line(proc, "no display", timeout=20)
        _read_line(proc, f"open http://127.0.0.1:{web}/", timeout=20)
    finally:
        rc, _, err = stop_service(proc, timeout=10)
    assert rc == 0, err[-3000:]


def test_save_mode_needs_a_path():
    proc = start_service("imubus_viz", ["--mode", "save"])
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 2 and "--mode save needs --rrd" in err


def test_a_foreign_attitude_stream_is_drawn_and_a_killed_service_marked_gone(rendezvous, tmp_path):
    path = tmp_path / "viz.rrd"
    common = [*rendezvous.service_args(DEV), "--status-period", "0.2"]
    viz = start_service("imubus_viz", ["--mode", "save", "--rrd", str(path), *common])
    # A fusion service imubus knows nothing of, under a name no option names.
    theirs = start_script(EXTERNAL_FUSE, ["--name", "theirs", *common])
    s = rendezvous.session
    sub, status = _latest_status(s)
    alive = set()  # a service's token says its subscriptions are in place
    sub_alive = s.liveliness().declare_subscriber(keys.alive(DEV, "*"), lambda x: alive.add(keys.parse(x.key_expr)[2]),
                                                 history=True)
    try:
        cal = s.declare_publisher(keys.calibrated(DEV))
        wait_until(lambda: {"viz", "theirs"} <= alive or viz.poll() is not None or theirs.poll() is not None,
                   timeout=30, what="viz and the foreign service up")
        assert viz.poll() is None and theirs.poll() is None
        batch = _batches(40)[Kind.CALIBRATED]
        batch["flags"][0] |= RESTART
        cal.put(codec.encode(Kind.CALIBRATED, batch))
        wait_until(lambda: (status() or {}).get("counters", {}).get("attitude_samples") == 40, timeout=15,
                   what="viz drawing the foreign attitude")
        theirs.kill()  # no clean exit, no final report: only its token's disappearance tells
        killed_ns = time.time_ns()
        theirs.communicate(timeout=10)
        time.sleep(1.0)
    finally:
        sub.undeclare()
        sub_alive.undeclare()
        if theirs.poll() is None:
            stop_service(theirs)
        rc, _, err = stop_service(viz, timeout=10)
    assert rc == 0, err[-3000:]
    summary = rrd.summary(path)
    assert summary["attitude/theirs/pose"] == 40 and summary["attitude/theirs/angles"] == 40
    texts = [t[0] for t in rrd.column(path, "status/theirs", "TextLog:text")]
    gone = [i for i, t in enumerate(texts) if t.startswith("theirs gone: its liveliness token is withdrawn")]
    assert gone, texts
    stamps = [t.value for chunk in rr.chunk.RrdReader(str(path)).stream()
              if chunk.entity_path == "/status/theirs" and not chunk.is_static
              for t in chunk.to_record_batch().column("host_time")]
    lag_s = (stamps[gone[0]] - killed_ns) / 1e9
    assert lag_s < 0.5, f"marked gone {lag_s:.2f} s after the kill"
