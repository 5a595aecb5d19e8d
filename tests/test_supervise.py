"""`imubus up` keeps its services running: a killed one is started again with back-off, the others carry
on, what is gone is shown at once, and a foreign fusion command runs under the same supervision."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port, peer_config, wait_until
from imubus.supervise import Backoff, Child, environment_for, exit_reason
from imubus_contract import codec, keys
from imubus_contract.messages import RESTART

DEVICE = "sup"


# -- the policy ------------------------------------------------------------------------------------
class _Exited:
    returncode = -9

    def poll(self):
        return self.returncode


def _child() -> Child:
    child = Child("fuse", ["true"], {})
    child.proc, child.state = _Exited(), "running"
    return child


def test_back_off_doubles_to_its_bound_and_resets_after_a_healthy_run():
    policy = Backoff(first_s=0.5, max_s=4.0, healthy_s=60.0, max_restarts=100, window_s=10.0)
    child, now, delays = _child(), 1000.0, []
    for _ in range(6):
        assert child.schedule(now, policy)
        delays.append(child.delay_s)
        now = child.restart_at
        child.restart(now)
        child.proc = _Exited()
        now += 1.0  # dies a second after each start
    assert delays == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    now += 60.0  # then a minute of health
    assert child.schedule(now, policy) and child.delay_s == 0.5


def test_too_many_restarts_within_the_window_gives_up():
    policy = Backoff(first_s=0.5, max_s=10.0, max_restarts=3, window_s=60.0)
    child, now = _child(), 0.0
    for _ in range(3):
        assert child.schedule(now, policy)
        at = child.restart_at
        child.restart(at)
        child.proc, now = _Exited(), at + 1.0
    assert not child.schedule(now, policy) and child.state == "gave_up"
    later = _child()
    later.restarts.extend([0.0, 1.0, 2.0])
    assert later.schedule(100.0, policy)  # restarts older than the window do not count


def test_exit_reasons_and_the_environment_of_a_foreign_command():
    assert exit_reason(-9) == "killed by SIGKILL" and exit_reason(3) == "exited with code 3"
    env = environment_for(["--zenoh-mode", "peer", "--zenoh-connect", "tcp/127.0.0.1:7", "--zenoh-listen",
                           "tcp/127.0.0.1:0"], "imu9", {"PATH": "/bin"})
    assert env == {"PATH": "/bin", "IMUBUS_DEVICE": "imu9", "IMUBUS_ZENOH_MODE": "peer",
                   "IMUBUS_ZENOH_CONNECT": "tcp/127.0.0.1:7", "IMUBUS_ZENOH_LISTEN": "tcp/127.0.0.1:0"}


# -- the real thing --------------------------------------------------------------------------------
class Pipeline:
    """`imubus up` on the simulator and a session of this test on its rendezvous."""

    def __init__(self, *extra, algorithm="inertial"):
        self.port = free_port()
        self.proc = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--device", DEVICE, "--zenoh-port",
                                      str(self.port), "--viz", "none", "--duration", "120", "--print-period", "0.3",
                                      "--algorithm", algorithm, *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lock = threading.Lock()
        self.attitude: list[tuple[float, np.ndarray]] = []  # (arrival monotonic s, batch)
        self.raw: list[np.ndarray] = []
        self.status: dict[str, dict] = {}
        wait_until(lambda: self.proc.poll() is not None or self._connect(), 30, what="up's rendezvous")
        assert self.proc.poll() is None, self.proc.communicate()[1][-3000:]

    def _connect(self) -> bool:
        try:
            self.session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{self.port}"]))
        except zenoh.ZError:
            return False
        self.subs = [self.session.declare_subscriber(keys.attitude(DEVICE, "*"), self._on_attitude),
                     self.session.declare_subscriber(keys.raw(DEVICE), self._on_raw),
                     self.session.declare_subscriber(keys.status(DEVICE, "*"), self._on_status)]
        return True

    def _on_attitude(self, sample):
        with self.lock:
            self.attitude.append((time.monotonic(), str(sample.key_expr), codec.decode(sample.payload.to_bytes())[1]))

    def _on_raw(self, sample):
        with self.lock:
            self.raw.append(codec.decode(sample.payload.to_bytes())[1])

    def _on_status(self, sample):
        report = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.status[report["service"]] = report

    def attitude_after(self, t: float, key: str | None = None) -> float | None:
        """Arrival of the first attitude after monotonic time t (of key, or any), or None."""
        with self.lock:
            return next((a for a, k, _ in self.attitude if a > t and (key is None or k == key)), None)

    def pid(self, service: str) -> int:
        with self.lock:
            return self.status["up"]["detail"]["services"][service]["pid"]

    def stop(self) -> tuple[int, str, str]:
        for s in self.subs:
            s.undeclare()
        self.session.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=60)
        return self.proc.returncode, out, err


def _recovery_s(p: Pipeline, service: str, key: str | None = None) -> float:
    """Kill -9 the service; seconds until attitude flows again."""
    wait_until(lambda: p.attitude_after(time.monotonic() - 0.5, key), 30, what="attitude before the kill")
    pid = p.pid(service)
    killed = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: p.pid(service) != pid, 10, what=f"{service} started again")
    # Attitude flowing again: a sample that arrived after the new process was running (samples still
    # queued from before the kill do not count).
    wait_until(lambda: p.attitude_after(killed + 0.3, key), 10, what=f"attitude after killing {service}")
    return p.attitude_after(killed + 0.3, key) - killed


def test_killed_services_are_restarted_and_attitude_flows_again_within_3_s():
    p = Pipeline()
    try:
        wait_until(lambda: "up" in p.status and p.status.get("calibrate", {}).get("detail", {}).get("zero_rate")
                   == "calibrated", 30, what="up's status and a measured gyro zero")
        measured = p.status["calibrate"]["detail"]["calibration"]
        recovery = {s: _recovery_s(p, s) for s in ("calibrate", "fuse", "acquire")}
        wait_until(lambda: all(p.status["up"]["counters"].get(f"restarts_{s}") == 1 for s in recovery), 5,
                   what="the restarts in up's status")
        wait_until(lambda: p.status["calibrate"]["pid"] == p.pid("calibrate"), 10, what="the new calibrate's status")
        calibrate = p.status["calibrate"]["detail"]
    finally:
        code, out, err = p.stop()
    print("kill -9 to attitude again:", {s: round(t, 2) for s, t in recovery.items()})
    assert all(t < 3.0 for t in recovery.values()), recovery
    assert code == 0, err[-3000:]
    for service in recovery:
        assert re.search(rf"imubus up: {service} killed by SIGKILL; restarting it in 0.5 s", err), err[-3000:]
    assert "restarts: acquire 1, calibrate 1, fuse 1" in err
    assert "GONE: " in out  # the progress line said so while one was down
    # The restarted calibrate reloaded the calibration in force rather than measuring again.
    assert calibrate["zero_rate"] == "skipped" and calibrate["calibration"] == measured
    # The restarted acquire began a new run, flagged so downstream can tell it from a loss.
    raw = np.concatenate(p.raw)
    restarts = np.flatnonzero(raw["flags"] & RESTART)
    assert len(restarts) and raw["seq"][restarts[-1]] == 0 and restarts[-1] > 0  # a new run after the old one


def test_a_service_restarted_too_often_is_given_up_and_the_rest_kept():
    p = Pipeline("--max-restarts", "1", "--on-give-up", "keep")
    try:
        wait_until(lambda: "up" in p.status, 30, what="up's status report")
        _recovery_s(p, "fuse")
        os.kill(p.pid("fuse"), signal.SIGKILL)
        wait_until(lambda: p.status["up"]["detail"]["services"]["fuse"]["state"] == "gave_up", 10,
                   what="fuse given up on")
        before = sum(map(len, p.raw))
        wait_until(lambda: sum(map(len, p.raw)) > before + 100, 10, what="raw samples after giving up on fuse")
        assert p.proc.poll() is None  # the others carry on
    finally:
        code, out, err = p.stop()
    assert "giving up on fuse: killed by SIGKILL, after 1 restarts within 60 s; the others carry on" in err


def test_giving_up_stops_everything_by_default():
    p = Pipeline("--max-restarts", "0")
    try:
        wait_until(lambda: "up" in p.status, 30, what="up's status report")
        os.kill(p.pid("calibrate"), signal.SIGKILL)
        p.proc.wait(30)
    finally:
        code, out, err = p.stop()
    assert code == 1 and "giving up on calibrate" in err and "stopping everything" in err


def test_a_foreign_fusion_command_runs_under_the_same_supervision():
    command = f"{sys.executable} -m imubus_fuse --algorithm madgwick"  # any program that speaks the contract
    p = Pipeline("--no-fuse", "--fuse-command", command)
    key = keys.attitude(DEVICE, "madgwick")
    try:
        wait_until(lambda: "up" in p.status, 30, what="up's status report")
        assert _recovery_s(p, "fuse-command-1", key) < 3.0
        with p.lock:
            names = {k for _, k, _ in p.attitude}
    finally:
        code, out, err = p.stop()
    assert code == 0, err[-3000:]
    assert names == {key}, names  # in place of the built-in fuse
    assert "imubus up: madgwick t=" in out, out[-2000:]  # the progress line follows the foreign stream
