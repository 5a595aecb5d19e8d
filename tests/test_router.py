"""The deployed topology: every service a Zenoh client of one router, as in docker-compose.yml.

The router is eclipse-zenoh's own, opened in this process; with a `zenohd` on the PATH (or in
IMUBUS_ZENOHD) the same run goes through the real router too.
"""

import json
import os
import shutil
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh

from conftest import free_port, peer_config, start_service, stop_service, wait_until
from imubus_contract import codec, keys
from imubus_contract.frames import angle_between
from imubus_contract.messages import Kind

DEVICE = "routed"
ALGORITHMS = "starlino,vqf"
RUN_S = 4.0
REST_S = 1.5  # the simulator's script starts at rest for longer than this
REST_ERROR_DEG = 1.0  # fused up vs truth while resting, once calibrate has measured the zero rate


def _zenohd() -> str | None:
    return os.environ.get("IMUBUS_ZENOHD") or shutil.which("zenohd")


@pytest.fixture(params=["in-process", "zenohd"])
def router(request, tmp_path):
    """The endpoint of a running router on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if request.param == "in-process":
        session = zenoh.open(peer_config([endpoint], [], "router"))
        yield endpoint
        session.close()
        return
    binary = _zenohd()
    if binary is None:
        pytest.skip("no zenohd on the PATH (cargo install zenohd --version <zenoh's>) or in IMUBUS_ZENOHD")
    log = tmp_path / "zenohd.log"  # a file, not a pipe nobody reads, which could fill and stall it
    with log.open("w") as out:
        proc = subprocess.Popen([binary, "--listen", endpoint, "--no-multicast-scouting"],
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        assert _listening(endpoint, proc), f"zenohd did not listen on {endpoint}: {log.read_text()[-2000:]}"
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _listening(endpoint: str, proc: subprocess.Popen) -> bool:
    """Wait until something accepts TCP connections on endpoint; False if proc exits first."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def up():
        if proc.poll() is not None:
            return "exited"
        with socket.socket() as s:
            return s.connect_ex((host, int(port))) == 0 or None

    return wait_until(up, timeout=20, what="zenohd to listen") is True


def test_services_as_clients_of_a_router(router):
    client = ["--device", DEVICE, "--zenoh-mode", "client", "--zenoh-connect", router, "--status-period", "0.2"]
    session = zenoh.open(peer_config([], [router], "client"))  # a monitor on another machine, through the router
    got, lock = {Kind.ATTITUDE: {}, Kind.TRUTH: []}, threading.Lock()

    def on_data(sample):
        kind, batch = codec.decode(sample.payload.to_bytes())
        with lock:
            if kind == Kind.TRUTH:
                got[kind].append(batch)
            else:
                got[kind].setdefault(str(sample.key_expr).rsplit("/", 1)[1], []).append(batch)

    alive, fuse_status = set(), []
    subs = [session.declare_subscriber(keys.status(DEVICE, "fuse"),
                                       lambda s: fuse_status.append(json.loads(s.payload.to_string()))),
            session.declare_subscriber(keys.attitude(DEVICE, "*"), on_data),
            session.declare_subscriber(keys.truth(DEVICE), on_data),
            session.liveliness().declare_subscriber(keys.alive(DEVICE, "*"), lambda s: alive.add(str(s.key_expr)))]
    consumers = [start_service("imubus_calibrate", client),
                 start_service("imubus_fuse", [*client, "--algorithm", ALGORITHMS])]
    try:
        wait_until(lambda: {keys.alive(DEVICE, s) for s in ("calibrate", "fuse")} <= alive
                   or any(p.poll() is not None for p in consumers),
                   timeout=30, what="calibrate and fuse to come up through the router")
        assert all(p.poll() is None for p in consumers), [p.communicate()[1][-2000:] for p in consumers]
        acquire = subprocess.run([sys.executable, "-m", "imubus_acquire", *client, "--source", "sim",
                                  "--duration", str(RUN_S)], capture_output=True, text=True, timeout=RUN_S + 30)
        assert acquire.returncode == 0, acquire.stderr[-3000:]
        published = int(RUN_S * 200)
        wait_until(lambda: all(sum(map(len, got[Kind.ATTITUDE].get(a, []))) >= published - 1
                               for a in ALGORITHMS.split(",")),
                   timeout=15, what="every published sample fused by both algorithms")
        # Calibrate measured the zero rate once: a new calibration_id, on which every filter restarted.
        algos = wait_until(lambda: fuse_status and fuse_status[-1]["detail"]["algorithms"], what="a fuse status")
        wait_until(lambda: all(a["restarts_on_new_calibration"] == 1
                               for a in fuse_status[-1]["detail"]["algorithms"].values()),
                   timeout=5, what=f"one restart per algorithm on the new calibration, not {algos}")
    finally:
        results = [stop_service(p) for p in consumers]
        for s in subs:
            s.undeclare()
        session.close()
    assert [code for code, _, _ in results] == [0, 0], [err[-2000:] for _, _, err in results]

    truth = np.concatenate(got[Kind.TRUTH])
    up_true = {int(s): u for s, u in zip(truth["seq"], truth["up"])}
    for algorithm in ALGORITHMS.split(","):
        att = np.concatenate(got[Kind.ATTITUDE][algorithm])
        assert att["seq"].tolist() == list(range(int(att["seq"][0]), int(att["seq"][0]) + len(att)))
        rest = (att["t_sensor_ns"] > 1.0e9) & (att["t_sensor_ns"] < REST_S * 1e9)  # zero rate measured by 1 s
        err = np.degrees(angle_between(att["rest"][rest], np.array([up_true[int(s)] for s in att["seq"][rest]])))
        assert rest.sum() > 50 and err.max() < REST_ERROR_DEG, (algorithm, rest.sum(), err.max())
