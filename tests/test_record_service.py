"""The record service over real Zenoh sessions: every key of a device byte for byte, the calibrations,
splitting, 8 kHz without a drop, and what a SIGKILL or a full disk leaves."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import zenoh
from mcap_ros2._dynamic import generate_dynamic

from conftest import free_port, peer_config, start_service, stop_service, wait_until, wait_until_holding_stops
from imubus_contract import codec, keys, messages, recording, ros2
from imubus_contract.messages import RESTART, Kind

DEV = "rec"
DATA = ("raw", "calibrated", "truth")


class Seen:
    """A test subscriber: every payload by key, with its arrival time (ns)."""

    def __init__(self, session: zenoh.Session, expr: str):
        self.by_key: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.by_key[str(sample.key_expr)].append((time.time_ns(), sample.payload.to_bytes()))

    def payloads(self, key: str, before_ns: int | None = None) -> list[bytes]:
        with self._lock:
            return [p for t, p in self.by_key[key] if before_ns is None or t < before_ns]

    def close(self) -> None:
        self._sub.undeclare()


def _wait_alive(session: zenoh.Session, service: str, proc: subprocess.Popen, timeout: float = 30) -> None:
    alive = threading.Event()
    sub = session.liveliness().declare_subscriber(
        keys.alive(DEV, service), lambda s: alive.set() if s.kind == zenoh.SampleKind.PUT else None, history=True)
    try:
        wait_until(lambda: alive.is_set() or proc.poll() is not None, timeout, what=f"{service} alive")
        assert proc.poll() is None, proc.stderr.read()[-3000:]
    finally:
        sub.undeclare()


def _read(*paths) -> tuple[list[recording.Entry], list[recording.Reading]]:
    entries, readings = [], []
    for path in paths:
        reading = recording.Reading(str(path))
        entries += list(recording.read(path, reading))
        readings.append(reading)
    return entries, readings


def _by_topic(entries, encoding=recording.IMUBUS_ENCODING) -> dict[str, list[bytes]]:
    out = defaultdict(list)
    for e in entries:
        if e.encoding == encoding:
            out[e.topic].append(e.data)
    return out


def _last_status(seen: Seen, service: str = "record") -> dict:
    return json.loads(seen.payloads(keys.status(DEV, service))[-1])


# -- the whole pipeline ------------------------------------------------------------------------------
def test_up_records_every_key_from_the_first_sample(tmp_path):
    port, out = free_port(), tmp_path / "up.mcap"
    session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    seen = Seen(session, f"imu/{DEV}/**")
    try:
        proc = subprocess.run([sys.executable, "-m", "imubus", "up", "--device", DEV, "--zenoh-port", str(port),
                               "--viz", "none", "--algorithm", "starlino", "--duration", "8", "--print-period", "0",
                               "--record", str(out)], capture_output=True, text=True, timeout=90)
    finally:
        seen.close()
        session.close()
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "all 4 services stopped cleanly" in proc.stdout and f"recording to {out}" in proc.stdout
    entries, (reading,) = _read(out)
    assert reading.complete and not reading.problem
    recorded = _by_topic(entries)
    # Byte for byte, in the order of arrival: what the test's subscriber got (it may have joined a little later).
    for key in [keys.raw(DEV), keys.calibrated(DEV), keys.truth(DEV), keys.attitude(DEV, "starlino")]:
        got = seen.payloads(key)
        assert len(got) > 500 and recorded[key][-len(got):] == got, key
    # From the first sample: acquire waited for the recorder.
    first = codec.decode(recorded[keys.raw(DEV)][0])[1][0]
    assert first["seq"] == 0 and first["flags"] & RESTART
    statuses = _by_topic(entries, recording.JSON)
    for service in ("acquire", "calibrate", "fuse"):
        got = seen.payloads(keys.status(DEV, service))
        assert got and set(got) <= set(statuses[keys.status(DEV, service)]), service
    assert json.loads(statuses[keys.status(DEV, "acquire")][-1])["state"] == "stopped"  # stopped after acquire
    # The calibration in force, from its queryable, for every calibration_id the samples carry.
    replies = [json.loads(p) for p in statuses[keys.calibration(DEV)]]
    cal_ids = {int(i) for p in recorded[keys.calibrated(DEV)] for i in codec.decode(p)[1]["calibration_id"]}
    assert replies and all(r["board"] == "acc_gyro" for r in replies)
    assert cal_ids <= {r["bus_id"] for r in replies}
    # The ROS 2 mirrors: one sensor_msgs/msg/Imu per calibrated sample, and per attitude sample.
    decode = generate_dynamic(ros2.IMU, ros2.IMU_MSGDEF)[ros2.IMU]
    cal = np.concatenate([codec.decode(p)[1] for p in recorded[keys.calibrated(DEV)]])
    imu = [decode(e.data) for e in entries if e.topic == f"/{DEV}/calibrated"]
    assert len(imu) == len(cal)
    for msg, rec in zip(imu[::97], cal[::97]):
        assert msg.header.frame_id == DEV
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == rec["t_host_ns"]
        assert [msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z] == rec["acc"].tolist()
        assert msg.orientation_covariance[0] == -1.0  # REP-145: no orientation in a calibrated sample
    assert sum(e.topic == f"/{DEV}/attitude/starlino" for e in entries) == len(
        np.concatenate([codec.decode(p)[1] for p in recorded[keys.attitude(DEV, "starlino")]]))
    info = subprocess.run([sys.executable, "-m", "imubus", "info", str(out)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert f"Topic: {keys.raw(DEV)} | Type: imubus/v1/RAW | Count: {len(recorded[keys.raw(DEV)])}" in info.stdout
    assert "Gaps: none" in info.stdout and f"Device:            {DEV} (algorithms starlino;" in info.stdout
    assert "Recovered" not in info.stdout


# -- a killed recorder ---------------------------------------------------------------------------------
def test_a_recorder_killed_with_sigkill_leaves_all_but_the_last_second(rendezvous, tmp_path):
    out = tmp_path / "killed.mcap"
    s = rendezvous.session
    seen = Seen(s, f"imu/{DEV}/**")
    recorder = start_service("imubus_record", [str(out), *rendezvous.service_args(DEV)])
    acquire = None
    try:
        _wait_alive(s, "record", recorder)
        acquire = start_service("imubus_acquire", [*rendezvous.service_args(DEV), "--source", "sim", "--rate", "1000",
                                                   "--batch", "10"])
        wait_until(lambda: len(seen.payloads(keys.raw(DEV))) >= 300, 30, what="3 s of raw samples")
        killed_ns = time.time_ns()
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(10)
        time.sleep(0.3)
    finally:
        if acquire is not None:
            stop_service(acquire)
        if recorder.poll() is None:
            stop_service(recorder)
        seen.close()
    entries, (reading,) = _read(out)
    assert not reading.complete and "ends early" in reading.problem
    recorded = _by_topic(entries)
    for key in (keys.raw(DEV), keys.truth(DEV)):
        before = seen.payloads(key, killed_ns)
        must = seen.payloads(key, killed_ns - 1_000_000_000)
        kept = recorded[key]
        assert kept == before[:len(kept)], key  # byte for byte, nothing in between lost
        assert len(kept) >= len(must), f"{key}: {len(kept)} of the {len(must)} payloads older than 1 s"
        print(f"recovered after SIGKILL ({key}): {len(kept)} of {len(before)} payloads "
              f"({len(kept) / len(before):.1%}), lost the last {(len(before) - len(kept)) * 10 / 1000:.2f} s")
    info = subprocess.run([sys.executable, "-m", "imubus", "info", str(out)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    recovered = [line for line in info.stdout.splitlines() if line.startswith("Recovered:")]
    assert len(recovered) == 1 and "ends early" in recovered[0]


# -- split, calibrations, extra keys, the imubus record command ------------------------------------------
def _calibration(bus_id: int) -> dict:
    return {"id": f"{bus_id:08x}", "bus_id": bus_id, "board": "test", "methods": ["zero-rate"], "calibration": "x"}


def test_a_split_recording_is_complete_and_every_part_has_the_calibration(rendezvous, tmp_path):
    out = tmp_path / "split.mcap"
    s = rendezvous.session
    current = {"reply": _calibration(0x1111)}
    queries = []

    def on_query(query):
        queries.append(str(query.key_expr))
        query.reply(keys.calibration(DEV), json.dumps(current["reply"]), encoding=zenoh.Encoding.APPLICATION_JSON)

    queryable = s.declare_queryable(keys.calibration(DEV), on_query)
    pub = s.declare_publisher(keys.calibrated(DEV), congestion_control=zenoh.CongestionControl.BLOCK)
    other = s.declare_publisher("other/thing")
    # `imubus record`, the same main as imubus-record; imu/** matches the device's keys again: stored once.
    recorder = start_service("imubus", ["record", str(out), "--max-duration", "1", "--keys", "other/**", "imu/**",
                                        *rendezvous.service_args(DEV)])
    sent = []
    try:
        _wait_alive(s, "record", recorder)
        wait_until(lambda: queries, 10, what="the query for the calibration in force at the start")
        for i in range(700):  # 3.5 s at 200 Hz, one sample a payload; a new calibration half-way
            if i == 350:
                current["reply"] = _calibration(0x2222)
            b = messages.empty(Kind.CALIBRATED, 1)
            b["seq"], b["t_host_ns"], b["calibration_id"] = i, time.time_ns(), 0x1111 if i < 350 else 0x2222
            b["flags"] = RESTART if i == 0 else 0
            sent.append(codec.encode(Kind.CALIBRATED, b))
            pub.put(sent[-1])
            if i == 10:
                other.put(b"not imubus", encoding=zenoh.Encoding.TEXT_PLAIN)
            time.sleep(0.005)
        time.sleep(0.5)
    finally:
        code, _, err = stop_service(recorder)
        queryable.undeclare()
        pub.undeclare()
        other.undeclare()
    assert code == 0, err[-3000:]
    parts = sorted(tmp_path.glob("split_*.mcap"), key=lambda p: int(p.stem.split("_")[1]))
    assert [p.name for p in parts] == [f"split_{i}.mcap" for i in range(len(parts))] and len(parts) >= 3
    assert not out.exists()
    entries, readings = _read(*parts)
    assert all(r.complete for r in readings)
    assert _by_topic(entries)[keys.calibrated(DEV)] == sent  # the union: every payload once, in order
    assert [e.data for e in entries if e.topic == "other/thing"] == [b"not imubus"]
    assert {e.encoding for e in entries if e.topic == "other/thing"} == {"text/plain"}
    for part in parts[1:]:  # each later part begins with the calibration in force, repeated
        first = next(iter(recording.read(part)))
        assert first.topic == keys.calibration(DEV) and json.loads(first.data)["bus_id"] in (0x1111, 0x2222)
    replies = [json.loads(e.data)["bus_id"] for e in entries if e.topic == keys.calibration(DEV)]
    assert replies[0] == 0x1111 and 0x2222 in replies  # the one at the start, and the new one
    info = subprocess.run([sys.executable, "-m", "imubus", "info", *map(str, reversed(parts))], capture_output=True,
                          text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert [line.split()[-1] for line in info.stdout.splitlines()[:len(parts)]] == [str(p) for p in parts]
    assert f"Topic: {keys.calibrated(DEV)} | Type: imubus/v1/CALIBRATED | Count: 700 | Samples: 700" in info.stdout
    assert "Gaps: none" in info.stdout  # the parts continue one another
    assert "00001111 (board test, zero-rate; 350 samples" in info.stdout
    assert "00002222 (board test, zero-rate; 350 samples" in info.stdout


# -- 8 kHz ---------------------------------------------------------------------------------------------
def _payloads_8k(seconds: float, batch: int = 10, rate: int = 8000) -> list[list[tuple[str, bytes]]]:
    """Per batch, the payloads of a pipeline with one algorithm at `rate` Hz."""
    out = []
    t0 = time.time_ns()
    for start in range(0, int(seconds * rate), batch):
        seqs = np.arange(start, start + batch)
        group = []
        for key, kind in ((keys.raw(DEV), Kind.RAW), (keys.calibrated(DEV), Kind.CALIBRATED),
                          (keys.attitude(DEV, "a"), Kind.ATTITUDE), (keys.truth(DEV), Kind.TRUTH)):
            b = messages.empty(kind, batch)
            b["seq"], b["t_host_ns"] = seqs, t0 + seqs * (10**9 // rate)
            if kind in (Kind.ATTITUDE, Kind.TRUTH):
                b["q"] = [1, 0, 0, 0]
            group.append((key, codec.encode(kind, b)))
        out.append(group)
    return out


def test_8_khz_in_batches_of_10_is_recorded_without_a_drop(rendezvous, tmp_path):
    out = tmp_path / "fast.mcap"
    s = rendezvous.session
    seen = Seen(s, keys.status(DEV, "record"))
    batches = _payloads_8k(5.0)
    pubs = {key: s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) for key, _ in batches[0]}
    recorder = start_service("imubus_record", [str(out), "--status-period", "0.5", *rendezvous.service_args(DEV)])
    try:
        _wait_alive(s, "record", recorder)
        period = 10 / 8000
        start = time.monotonic()
        for i, group in enumerate(batches):  # an absolute schedule: late batches are caught up at once
            delay = start + i * period - time.monotonic()
            if delay > 0.002:
                time.sleep(delay)
            for key, payload in group:
                pubs[key].put(payload)
        late_s = time.monotonic() - start - len(batches) * period
        time.sleep(1.0)
    finally:
        code, _, err = stop_service(recorder, timeout=30)
        for p in pubs.values():
            p.undeclare()
    assert code == 0, err[-3000:]
    assert late_s < 1.0, f"the test publisher fell {late_s:.1f} s behind"
    wait_until(lambda: seen.payloads(keys.status(DEV, "record")) and _last_status(seen)["state"] == "stopped",
               10, what="the recorder's last status")
    report = _last_status(seen)
    seen.close()
    assert not any(k.startswith("dropped_") for k in report["counters"]), report["counters"]
    assert report["counters"]["samples_recorded"] == 4 * 40_000
    entries, (reading,) = _read(out)
    assert reading.complete
    recorded = _by_topic(entries)
    for j, (key, _) in enumerate(batches[0]):
        assert recorded[key] == [group[j][1] for group in batches], key
    detail = report["detail"]
    assert detail["keys"][keys.raw(DEV)] == len(batches) and detail["bytes"] == os.path.getsize(out)
    print(f"8 kHz: {len(batches) * 4} payloads, queue peak {detail['queue_peak']} of 16384, "
          f"{detail['messages']} messages, {detail['bytes'] / 5 / 2**20:.2f} MiB/s")


# -- a full disk ---------------------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 192 KiB tmpfs mounted for the test (root only); skipped where it cannot be mounted."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=192k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_disk_stops_the_recorder_with_one_line_and_a_readable_file(rendezvous, small_disk):
    out = small_disk / "full.mcap"
    s = rendezvous.session
    seen = Seen(s, keys.raw(DEV))
    recorder = start_service("imubus_record", [str(out), "--compression", "none", *rendezvous.service_args(DEV)])
    acquire = None
    try:
        _wait_alive(s, "record", recorder)
        acquire = start_service("imubus_acquire", [*rendezvous.service_args(DEV), "--source", "sim", "--rate", "1000",
                                                   "--batch", "10"])
        recorder.wait(30)  # it stops by itself once the disk is full
    finally:
        if acquire is not None:
            stop_service(acquire)
        code, _, err = stop_service(recorder)
        seen.close()
    assert code == 1, err[-3000:]
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "No space left on device (the disk is full)" in errors[0], err[-3000:]
    entries, (reading,) = _read(out)
    assert not reading.complete
    kept = _by_topic(entries)[keys.raw(DEV)]
    assert kept and kept == seen.payloads(keys.raw(DEV))[:len(kept)]  # what fitted is there, byte for byte


# -- bad command lines ---------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, needle", [
    (["out.txt"], "out.txt: a recording's name ends in .mcap"),
    (["nodir/out.mcap"], "nodir/out.mcap: there is no directory nodir"),
    (["taken.mcap"], "taken.mcap exists: choose another name"),
    (["parts.mcap", "--max-size", "1000000"], "parts_0.mcap exists"),
    (["new.mcap", "--keys", "imu/**/x**"], "--keys 'imu/**/x**' is not a Zenoh key expression"),
    (["new.mcap", "--max-duration", "0"], "argument --max-duration: must be a positive number, got '0'"),
    (["new.mcap", "--compression", "gzip"], "argument --compression: invalid choice: 'gzip'"),
    (["new.mcap", "--device", "a/b"], "argument --device: invalid device 'a/b': use letters, digits"),
    (["new.mcap", "--device", "*"], "argument --device: a service needs a concrete device name, not a wildcard"),
])
@pytest.mark.parametrize("command", [["-m", "imubus_record"], ["-m", "imubus", "record"]])
def test_bad_command_lines_get_one_line_and_exit_code_2(tmp_path, argv, needle, command):
    (tmp_path / "taken.mcap").write_bytes(b"an earlier recording")
    (tmp_path / "parts_0.mcap").write_bytes(b"an earlier split recording")
    proc = subprocess.run([sys.executable, *command, *argv, "--zenoh-connect", "none"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
    assert (tmp_path / "taken.mcap").read_bytes() == b"an earlier recording"


def test_a_recorder_stopped_while_it_imports_exits_cleanly_with_a_complete_file(rendezvous, tmp_path):
    out = tmp_path / "early.mcap"
    proc = start_service("imubus_record", [str(out), *rendezvous.service_args(DEV), "--zenoh-listen", "none"])
    imported = wait_until_holding_stops(proc)
    code, _, err = stop_service(proc)
    assert not imported, "stops were held only once the imports were done"
    assert code == 0 and "Traceback" not in err, err[-3000:]
    _, (reading,) = _read(out)
    assert reading.complete
