"""viz --mode foxglove: a real pipeline served over the Foxglove WebSocket protocol, read by a plain client."""

import json
import re
import struct
import subprocess
import sys
import time

import pytest

from conftest import free_port, load_bench, stop_service

websockets = pytest.importorskip("websockets.sync.client")

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks (it refuses the older foxglove.websocket.v1)
MESSAGE_DATA = 0x01  # binary opcode: u8 op, u32 subscription id, u64 log time (ns), payload
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")  # the server's status message for an early subscription


def subscribe(ws, subs: dict[int, dict]) -> None:
    """Subscribe with ids subs' keys to the channels of its values."""
    wanted = [{"id": i, "channelId": c["id"]} for i, c in subs.items()]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))


def status_text(frame: str) -> str:
    """The message of a server's status message, or "" for any other JSON message."""
    return str(json.loads(frame).get("message", ""))


def protobuf_fields(b: bytes) -> dict[int, list]:
    """{field number: [values]} of one protobuf message."""
    out: dict[int, list] = {}
    for number, value in load_bench("cdp").protobuf_fields(b):
        out.setdefault(number, []).append(value)
    return out


def test_the_pipeline_is_served_to_a_foxglove_client(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--zenoh-port", str(free_port()), "--source", "sim",
                             "--rate", "200", "--viz", "foxglove", "--foxglove-port", str(port), "--print-period", "0",
                             "--display-rate", "20"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 40
        while True:  # the server is up once it accepts the protocol
            try:
                ws = websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5)
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, "no Foxglove server"
                time.sleep(0.3)
        with ws:
            assert ws.subprotocol == SUBPROTOCOL
            channels, server = {}, None
            wanted = {"/raw", "/calibrated", "/attitude/inertial", "/truth", "/tf", "/status"}
            while not wanted <= {c["topic"] for c in channels.values()}:
                msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
                if msg["op"] == "serverInfo":
                    server = msg
                elif msg["op"] == "advertise":
                    channels.update({c["id"]: c for c in msg["channels"]})
            assert server is not None and server["name"].startswith("imubus")
            by_topic = {c["topic"]: c for c in channels.values()}
            assert by_topic["/tf"]["schemaName"] == "foxglove.FrameTransform" and by_topic["/tf"]["encoding"] == "protobuf"
            assert by_topic["/status"]["schemaName"] == "foxglove.Log"
            assert by_topic["/calibrated"]["encoding"] == "json"
            subs = {i: by_topic[t] for i, t in enumerate(sorted(wanted))}
            subscribe(ws, subs)
            got: dict[str, list] = {t: [] for t in wanted}
            t_start, retried = time.monotonic(), 0
            while time.monotonic() - t_start < 3.0 or not all(got.values()):
                assert time.monotonic() < deadline + 20, {t: len(v) for t, v in got.items()}
                frame = ws.recv(timeout=10)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                    got[subs[sub]["topic"]].append((time.monotonic(), log_ns, frame[13:], time.time_ns()))
                elif isinstance(frame, str) and (unknown := UNKNOWN_CHANNEL.fullmatch(status_text(frame))):
                    # The SDK sends a channel's advertisement before it takes subscriptions to it, so a client
                    # that answers at once can be early, and is told so: it asks again.
                    retried += 1
                    assert retried <= 20, "the server keeps refusing a channel it advertised"
                    time.sleep(0.05)
                    subscribe(ws, {i: c for i, c in subs.items() if c["id"] == int(unknown[1])})
    finally:
        rc, out, err = stop_service(proc, timeout=20)
        print(err[-5000:])  # shown when the test fails: what the services said
    assert rc == 0, err[-3000:]
    # JSON samples at the display rate, not the sample rate: 20 Hz envelopes are at most 40 rows/s.
    cal = [json.loads(p) for _, _, p, _ in got["/calibrated"]]
    assert set(cal[0]) == {"t_sensor_s", "acc", "gyro"} and set(cal[0]["acc"]) == {"x", "y", "z"}
    assert 9.0 < abs(cal[-1]["acc"]["z"]) + abs(cal[-1]["acc"]["x"]) + abs(cal[-1]["acc"]["y"]) < 30.0  # m/s², ~g
    span = (got["/calibrated"][-1][0] - got["/calibrated"][0][0]) or 1.0
    assert len(cal) / span < 60, f"{len(cal)} messages in {span:.1f} s"
    angles = json.loads(got["/attitude/inertial"][-1][2])
    assert set(angles) == {"t_sensor_s", "roll", "pitch", "axz", "ayz"}
    # The attitude as a frame transform: world -> inertial, a unit quaternion.
    tf = protobuf_fields(got["/tf"][-1][2])
    frames = {got_tf[3][0].decode() for got_tf in (protobuf_fields(p) for _, _, p, _ in got["/tf"])}
    assert frames == {"inertial", "truth"} and tf[2] == [b"world"]
    q = protobuf_fields(tf[5][0])
    assert abs(sum(q.get(k, [0.0])[0] ** 2 for k in (1, 2, 3, 4)) - 1.0) < 1e-6
    # Fresh: the newest message was logged within 5 s of its arrival here (not of now: the stop came since).
    _, log_ns, _, arrived_ns = got["/calibrated"][-1]
    assert abs(arrived_ns - log_ns) < 5e9
    log = protobuf_fields(got["/status"][-1][2])
    names = {protobuf_fields(p)[4][0].decode() for _, _, p, _ in got["/status"]}  # the services that reported
    assert names & {"acquire", "calibrate", "fuse", "viz", "up"} and log[3][0]  # a name and a message
