"""Shared test helpers: free ports, a Zenoh rendezvous on loopback, waiting on conditions."""

import atexit
import importlib.util
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import zenoh

# Calibrate services started by tests save their calibrations here, not in the working tree.
if "IMUBUS_CALIBRATION_DIR" not in os.environ:
    os.environ["IMUBUS_CALIBRATION_DIR"] = tempfile.mkdtemp(prefix="imubus-test-calibrations-")
    atexit.register(shutil.rmtree, os.environ["IMUBUS_CALIBRATION_DIR"], ignore_errors=True)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
EXTERNAL_FUSE = REPO / "examples" / "external_fuse" / "external_fuse.py"  # a fusion service outside imubus


def _ephemeral_low() -> int:
    """The lowest port the kernel gives a client socket (Linux's default if it cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


_EPHEMERAL_LOW = _ephemeral_low()
_handed_out: set[int] = set()


def free_port() -> int:
    """A TCP port on loopback that is free right now, below the kernel's range for client sockets, and not given
    out before in this run. From inside that range, a peer that retries connecting to the port before its listener
    is up can be given it as its own and connect to itself (TCP self-connect), holding it: the listener then fails
    with "Address already in use"."""
    below = _EPHEMERAL_LOW > 11024  # else the kernel's range starts low: take the port it gives
    for _ in range(1000):
        port = random.randrange(_EPHEMERAL_LOW - 10000, _EPHEMERAL_LOW) if below else 0
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("no free TCP port on loopback")


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.02, what: str = "condition"):
    """Poll predicate() until it returns a truthy value; fail the test after timeout seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def peer_config(listen: list[str], connect: list[str], mode: str = "peer") -> zenoh.Config:
    """A config of the given mode (peer, client, router) on explicit endpoints with multicast scouting off."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


class Rendezvous:
    """A test's own Zenoh peer listening on a free loopback port that services connect to."""

    def __init__(self):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.session = zenoh.open(peer_config([self.endpoint], []))

    def service_args(self, device: str = "test0") -> list[str]:
        """Common flags for a service process joining this rendezvous."""
        return ["--device", device, "--zenoh-connect", self.endpoint, "--zenoh-listen", "tcp/127.0.0.1:0"]

    def close(self):
        self.session.close()


@pytest.fixture
def rendezvous():
    r = Rendezvous()
    yield r
    r.close()


def load_bench(name: str):
    """A bench/ script as a module, loaded by its path: bench/ on sys.path would shadow packages with its
    scripts' names (bench/serial.py)."""
    spec = importlib.util.spec_from_file_location(f"imubus_bench_{name}", REPO / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def start_service(module: str, args: list[str]) -> subprocess.Popen:
    """Start `python -m module args` with its output captured."""
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def start_script(path: Path, args: list[str]) -> subprocess.Popen:
    """Start `python path args` (a program outside the installed packages) with its output captured."""
    return subprocess.Popen([sys.executable, str(path), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def wait_until_holding_stops(proc: subprocess.Popen, timeout: float = 10.0) -> bool:
    """Wait until a starting service's entry module holds stops (it then catches SIGTERM) while the imports
    that follow still run (a few hundred ms); whether they were already done (Zenoh's library loaded).

    For a test that stops a service during its imports: a fixed sleep is outlasted by a slow start, and
    a signal before hold() interrupts the interpreter as it would any program.
    """
    deadline = time.monotonic() + timeout
    while not _catches(proc.pid, signal.SIGTERM) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    return _maps(proc.pid, "zenoh.abi3.so")


def _catches(pid: int, sig: int) -> bool:
    """Whether a process has a handler for sig (its SigCgt mask in /proc)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(mask >> (sig - 1) & 1)


def _maps(pid: int, name: str) -> bool:
    """Whether a process has a file of that name mapped (a loaded native library)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            return any(line.rstrip().endswith(name) for line in f)
    except OSError:
        return False


def stop_service(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str, str]:
    """SIGINT the process and wait for it; (exit code, stdout, stderr). Kills it after timeout."""
    if proc.poll() is None:
        proc.send_signal(2)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{proc.args} did not stop within {timeout} s after SIGINT:\n{err[-3000:]}")
    return proc.returncode, out, err
