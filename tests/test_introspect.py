"""`imubus ls`, `echo`, `hz`, `latency`, `check`: the pure parts, then against real services on loopback."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import EXTERNAL_FUSE, Rendezvous, start_script, start_service, stop_service, wait_until
from imubus import roster, streams
from imubus_contract import keys, messages
from imubus_contract.messages import GAP, HAS_BIAS, Kind

DEV = "intro"
ALGORITHMS = ("inertial", "starlino")


# -- the pure parts ----------------------------------------------------------------------------
def test_liveliness_decides_who_is_there_not_the_last_report():
    r = roster.Roster()
    running = {"state": "running", "uptime_s": 10.0, "pid": 42, "counters": {"samples": 2000, "dropped_decode": 3},
               "rates_hz": {"samples": 200.0, "batches": 20.0, "dropped_decode": 0.5},
               "latency_ms": {"p50": 1.25, "p99": 4.5, "n": 200}, "signature": "ab"}
    r.token("d", "fuse", True, now=0.0)
    r.status("d", "fuse", running, now=1.0)
    r.token("d", "calibrate", True, now=0.0)  # no report yet
    r.status("d", "acquire", {"state": "starting"}, now=1.0)  # no token yet
    r.status("d", "rogue", running, now=1.0)  # says running, never declared a token
    r.status("d", "record", {"state": "stopped"}, now=1.0)
    r.token("d", "record", False, now=1.5)  # a clean exit
    rows = {row["service"]: row for row in r.rows(now=2.0)}
    assert {s: row["state"] for s, row in rows.items()} == {
        "fuse": "running", "calibrate": "alive", "acquire": "starting", "rogue": "no token", "record": "stopped"}
    assert rows["fuse"]["uptime_s"] == 11.0 and rows["fuse"]["rate"] == ("samples", 200.0)
    assert roster.cells(rows["fuse"])[3:] == ("11.0 s", "200/s samples", "3 (0.5/s)", "1.25/4.50 ms", "yes", "42")
    assert r.pending()  # calibrate's first report is still to come

    r.token("d", "fuse", False, now=3.0)  # killed: its last report said running
    row = next(x for x in r.rows(now=3.5) if x["service"] == "fuse")
    assert row["state"] == "gone" and "rate" not in row and "latency_ms" not in row and row["uptime_s"] is None
    assert roster.cells(row)[2:5] == ("gone 0.5 s ago", "-", "-")
    text = roster.table(r.rows(now=3.5))
    assert text.splitlines()[0].split() == ["DEVICE", "SERVICE", "STATE", "UPTIME", "RATE", "DROPS", "LATENCY",
                                            "p50/p99", "SIGNED", "PID"]
    assert roster.headline(r.rows(now=3.5)) == "5 services on 1 device, 1 gone"


def test_a_report_of_any_shape_is_shown_not_trusted():
    r = roster.Roster()
    r.token("d", "odd", True, now=0.0)
    r.status("d", "odd", {"state": 3, "uptime_s": "long", "counters": [1], "rates_hz": {"x": float("nan")},
                          "latency_ms": {"p50": "fast"}, "pid": "me"}, now=0.0)
    r.status("d", "broken", None, now=0.0)
    cells = {row["service"]: roster.cells(row) for row in r.rows(now=1.0)}
    assert cells["odd"][2:] == ("alive", "-", "-", "0", "-", "no", "-")
    assert cells["broken"][2] == "no token"


def _records(kind, n):
    b = messages.empty(kind, n)
    b["seq"] = np.arange(n)
    b["t_sensor_ns"] = np.arange(n) * 5_000_000
    b["t_host_ns"] = 1_000_000_000 + b["t_sensor_ns"]
    return b


def test_sample_lines_and_json_show_every_value_and_flag():
    att = _records(Kind.ATTITUDE, 1)
    att["q"], att["rest"] = [1, 0, 0, 0], [0, 0, 1]
    att["bias"][0, 0] = np.nan
    att["flags"] = HAS_BIAS | GAP | 1 << 20
    line = streams.sample_line("imu/d/attitude/a", Kind.ATTITUDE, att[0], now_ns=1_002_000_000)
    assert line.startswith("imu/d/attitude/a  seq 0  t 0.000000 s  age 2.0 ms  roll    0.00°  pitch   -0.00°")
    assert "bias [nan 0.00000 0.00000] rad/s" in line and line.endswith("flags gap,has_bias,bit20")
    doc = streams.sample_json("imu/d/attitude/a", Kind.ATTITUDE, att[0])
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc  # valid JSON: NaN as null
    assert doc["bias"] == [None, 0.0, 0.0] and doc["q"] == [1.0, 0.0, 0.0, 0.0] and doc["kind"] == "attitude"
    assert doc["flag_names"] == ["gap", "has_bias", "bit20"]
    raw = _records(Kind.RAW, 1)
    raw["counts"] = [586, 630, 561, 571, 323, 0]
    assert "counts [586 630 561 571 323 0]" in streams.sample_line("imu/d/raw", Kind.RAW, raw[0], 0)
    assert streams.decode(b"IMUB\x01").error and streams.decode(b"\xff\xfe").error
    assert streams.decode(b'{"state": "running"}').document == {"state": "running"}


def test_rate_and_jitter_of_batched_payloads():
    rate = streams.Rate()
    for i in range(21):  # 10 samples per payload, 20 payloads a second, arrivals 50 ms ± 1 ms apart
        rate.add(i * 50_000_000 + (1_000_000 if i % 2 else 0), 10, t_sensor_ns=(i * 10 + 9) * 5_000_000)
    s = rate.summary()
    assert s["rate_hz"] == pytest.approx(200.0) and s["payload_hz"] == pytest.approx(20.0)
    assert s["sensor_hz"] == pytest.approx(200.0) and s["window"] == 21
    assert s["interval_ms"] == pytest.approx(50.0) and s["jitter_ms"] == pytest.approx(1.0, rel=0.01)
    assert (s["min_ms"], s["max_ms"]) == pytest.approx((49.0, 51.0))
    rate.add(21 * 50_000_000, 10, t_sensor_ns=0)  # a restarted source: its clock begins again
    assert rate.summary()["sensor_hz"] is None
    assert streams.Rate().summary() is None


def test_latency_per_period_and_over_the_run():
    lat = streams.Latency(keep=100)
    lat.add(10_000_000, np.array([9_000_000] * 100))  # 1 ms
    first = lat.take_period()
    lat.add(20_000_000, np.array([17_000_000] * 100))  # 3 ms
    assert first["n"] == 100 and first["p50"] == pytest.approx(1.0)
    assert lat.take_period()["p99"] == pytest.approx(3.0) and lat.take_period() is None
    run = lat.whole_run()
    assert run["n"] == 100 and run["min"] == pytest.approx(3.0)  # the oldest dropped past `keep`
    assert streams.latency_line("k", run).startswith("k: n 100  min 3.000  p50 3.000  p90 3.000")


# -- against real services ---------------------------------------------------------------------
def imubus(*argv, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "imubus", *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def bus():
    """acquire (simulator), calibrate and fuse on a rendezvous of the test's own."""
    r = Rendezvous()
    common = r.service_args(DEV) + ["--status-period", "0.5"]
    procs = [start_service("imubus_calibrate", common + ["--skip-zero-rate"]),
             start_service("imubus_fuse", common + ["--algorithm", ",".join(ALGORITHMS)])]
    alive, lock = set(), threading.Lock()

    def on_token(sample):
        with lock:
            alive.add(str(sample.key_expr).rsplit("/", 1)[-1])
    sub = r.session.liveliness().declare_subscriber(keys.alive(DEV, "*"), on_token, history=True)
    wait_until(lambda: {"calibrate", "fuse"} <= alive, 30, what="calibrate and fuse")
    procs.append(start_service("imubus_acquire", common + ["--source", "sim", "--rate", "200"]))
    wait_until(lambda: "acquire" in alive, 30, what="acquire")
    r.zenoh = ["--zenoh-connect", r.endpoint, "--zenoh-listen", "tcp/127.0.0.1:0"]
    r.common = common
    yield r
    sub.undeclare()
    for p in reversed(procs):
        stop_service(p)
    r.close()


def test_ls_lists_every_service_with_its_health(bus):
    out = imubus("ls", "--device", DEV, *bus.zenoh)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("DEVICE  SERVICE  ")
    rows = {line.split()[1]: line for line in lines[1:]}
    assert set(rows) == {"acquire", "calibrate", "fuse"}, out.stdout
    assert all(" running " in line for line in rows.values())
    assert "samples_published" in rows["acquire"] and " ms " in rows["fuse"]
    rows = json.loads(imubus("ls", "--json", *bus.zenoh).stdout)
    assert {(r["device"], r["service"]) for r in rows} == {(DEV, s) for s in ("acquire", "calibrate", "fuse")}
    assert all(190 < r["rate"][1] < 210 for r in rows), rows


def test_ls_watch_shows_a_killed_service_gone_at_once(bus):
    watch = subprocess.Popen([sys.executable, "-m", "imubus", "ls", "--watch", "--interval", "5", "--device", DEV,
                              *bus.zenoh], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[tuple[float, str]] = []
    threading.Thread(target=lambda: [lines.append((time.monotonic(), ln)) for ln in watch.stdout], daemon=True).start()
    victim = start_script(EXTERNAL_FUSE, ["--name", "victim", *bus.common])
    try:
        wait_until(lambda: any(ln.split()[1:3] == ["victim", "running"] for _, ln in lines if len(ln.split()) > 2),
                   40, what="the victim listed running")
        victim.kill()  # no final report: only its token's disappearance tells
        killed = time.monotonic()
        victim.communicate(timeout=10)
        when = wait_until(lambda: next((t for t, ln in lines if ln.split()[1:3] == ["victim", "gone"]), None),
                          10, what="the victim shown gone")
    finally:
        if victim.poll() is None:
            victim.kill()
        rc, _, err = stop_service(watch)
    assert rc == 0, err
    # At once: well before the next refresh (5 s) and before a missed status report (0.5 s) could tell.
    assert when - killed < 0.5, f"shown gone {when - killed:.2f} s after the kill"


def test_echo_decodes_every_stream_of_a_wildcard(bus):
    out = imubus("echo", f"imu/{DEV}/attitude/*", "--count", "40", "--json", *bus.zenoh)
    assert out.returncode == 0, out.stderr
    docs = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(docs) == 40 and {d["key"] for d in docs} == {f"imu/{DEV}/attitude/{a}" for a in ALGORITHMS}
    assert all(abs(np.linalg.norm(d["q"]) - 1) < 1e-9 and d["kind"] == "attitude" for d in docs)
    out = imubus("echo", f"imu/{DEV}/**", "--count", "300", *bus.zenoh)
    seen = {line.split()[0] for line in out.stdout.splitlines()}
    assert {f"imu/{DEV}/raw", f"imu/{DEV}/calibrated", f"imu/{DEV}/truth"} <= seen, seen
    assert any(line.startswith(f"imu/{DEV}/raw  seq ") and " counts [" in line for line in out.stdout.splitlines())


def test_hz_and_latency_on_wildcards(bus):
    out = imubus("hz", f"imu/{DEV}/*", "--seconds", "3.5", *bus.zenoh)
    assert out.returncode == 0, out.stderr
    last = {line.split(":")[0]: line for line in out.stdout.splitlines()}
    assert set(last) == {f"imu/{DEV}/{k}" for k in ("raw", "calibrated", "truth")}, out.stdout
    for line in last.values():
        hz = float(line.split(": ")[1].split()[0])
        assert 170 < hz < 230, line
        assert "sensor clock 200.00 Hz" in line and "jitter" in line
    out = imubus("latency", f"imu/*/attitude/*", "--seconds", "3.5", *bus.zenoh)
    assert out.returncode == 0, out.stderr
    run = [line for line in out.stdout.splitlines() if line.startswith("over the run: ")]
    assert [line.split()[3] for line in run] == [f"imu/{DEV}/attitude/{a}:" for a in ALGORITHMS], out.stdout
    for line in run:
        p50 = float(line.split(" p50 ")[1].split()[0])
        assert 0 < p50 < 200, line


def test_check_passes_on_every_built_in_stream(bus):
    out = imubus("check", f"imu/{DEV}/**", "--seconds", "4", *bus.zenoh)
    assert out.returncode == 0, out.stdout + out.stderr
    verdicts = dict(line.split(": ", 1) for line in out.stdout.splitlines())
    expected = {f"imu/{DEV}/{k}" for k in ("raw", "calibrated", "truth")} | {f"imu/{DEV}/attitude/{a}" for a in ALGORITHMS}
    assert set(verdicts) == expected, out.stdout
    assert all(v.endswith(": OK") for v in verdicts.values()), out.stdout


def test_check_flags_a_deliberately_broken_external_service(bus):
    broken = start_script(EXTERNAL_FUSE, ["--name", "broken", "--break", "repeat-seq,non-unit-q,nan,unknown-flags",
                                          *bus.common])
    try:
        out = imubus("check", f"imu/{DEV}/attitude/broken", "--seconds", "6", *bus.zenoh)
    finally:
        code, _, err = stop_service(broken)
    assert code == 0, err
    assert out.returncode == 1, out.stdout + out.stderr
    found = {}
    for line in out.stdout.splitlines()[:-1]:
        key, name, count, rest = line.split(": ", 3)
        found[name] = (int(count.split()[0]), int(count.split()[-1]))
    assert set(found) == {"seq_repeated", "q_not_unit", "nonfinite", "unknown_flags"}, out.stdout
    offsets = {"seq_repeated": 9, "q_not_unit": 20, "nonfinite": 30, "unknown_flags": 40}  # a repeat has seq - 1
    for name, (count, first_seq) in found.items():
        assert count >= 10 and first_seq % 50 == offsets[name], (name, count, first_seq)
    assert out.stdout.splitlines()[-1].endswith(": 4 kinds of violation")


@pytest.mark.parametrize("argv, needle", [
    (["echo", "imu//raw"], "'imu//raw' is not a key expression: Invalid Key Expr"),
    (["hz", "imu/*/raw", "--seconds", "nan"], "must be a positive number"),
    (["ls", "--device", "a/b"], "invalid device 'a/b'"),
    (["echo", "imu/x", "--count", "0"], "must be at least 1"),
])
def test_bad_arguments_are_one_line(argv, needle):
    out = imubus(*argv)
    assert out.returncode == 2 and needle in out.stderr and len(out.stderr.splitlines()) == 1, out.stderr


def test_nothing_on_the_key_is_said_and_an_error():
    out = imubus("check", "imu/nobody/raw", "--seconds", "0.5", "--zenoh-connect", "none")
    assert out.returncode == 1 and out.stderr.strip() == "imubus check: nothing to check on imu/nobody/raw in 0.5 s"
    out = imubus("echo", "imu/nobody/raw", "--seconds", "0.5", "--zenoh-connect", "none")
    assert out.returncode == 1 and "nothing received on imu/nobody/raw in 0.5 s" in out.stderr
    out = imubus("echo", "imu/x/raw", "--zenoh-config", "/nonexistent.json5")
    assert out.returncode == 1 and out.stderr.startswith("imubus echo: error: cannot open the Zenoh session: ")
    assert len(out.stderr.splitlines()) == 1
