"""The secured deployment: `imubus secure init`, `imubus up --secure`, roles enforced by the router,
and the attacks a foreign process tried on the open bus, replayed. Real processes, real TLS."""

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import free_port, wait_until
from imubus_contract import codec, keys, secure

DEVICE = "sec"
RATE_HZ = 200.0


def client_config(directory, role: str, endpoint: str, **auth) -> zenoh.Config:
    """A client of the router in a role, optionally with other credentials (user=, password=)."""
    config = zenoh.Config.from_file(str(directory / f"{role}.json5"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if auth:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return config


def refused(config: zenoh.Config) -> bool:
    """Whether the router refuses a session with this config."""
    try:
        zenoh.open(config).close()
    except zenoh.ZError:
        return True
    return False


class Counter:
    """Counts the samples of each key a session receives, and keeps the payloads of some."""

    def __init__(self, sess, expr: str):
        self.counts: dict[str, int] = {}
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self.sub = sess.declare_subscriber(expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            key = str(sample.key_expr)
            self.counts[key] = self.counts.get(key, 0) + 1
            if len(sample.payload) < 64:
                self.payloads.append(sample.payload.to_bytes())

    def count(self, key: str) -> int:
        with self._lock:
            return self.counts.get(key, 0)


def test_init_writes_a_deployment_once(tmp_path):
    directory = tmp_path / "dep"
    written = secure.init(directory, ["robot.local", "198.18.0.1"])
    assert sorted(p.name for p in written) == sorted(secure.FILES)
    for name in secure.FILES:
        mode = stat.S_IMODE((directory / name).stat().st_mode)
        assert mode == (0o600 if name in secure.PRIVATE else 0o644), (name, oct(mode))
    assert set(secure.certificate_names(directory)) == {"localhost", "127.0.0.1", "::1", "robot.local", "198.18.0.1"}
    for name in ("router.json5", *(f"{r}.json5" for r in secure.ROLES)):
        zenoh.Config.from_file(str(directory / name))  # zenoh itself reads every config
    monitor = (directory / "monitor.json5").read_text()
    assert "root_ca_certificate_base64" in monitor and str(directory) not in monitor  # one file to hand out
    passwords = dict(line.split(":", 1) for line in (directory / "credentials.txt").read_text().split())
    assert set(passwords) == set(secure.ROLES) and len(set(passwords.values())) == 3
    before = (directory / "ca.pem").read_bytes()
    proc = subprocess.run([sys.executable, "-m", "imubus", "secure", "init", str(directory)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--force" in proc.stderr and proc.stderr.count("\n") == 1
    assert (directory / "ca.pem").read_bytes() == before  # refused: nothing changed
    assert secure.init(directory, keep=True) == [] and (directory / "ca.pem").read_bytes() == before
    secure.init(directory, force=True)
    assert (directory / "ca.pem").read_bytes() != before


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    directory = tmp_path_factory.mktemp("secure") / "dep"
    secure.init(directory)
    return directory


@pytest.fixture(scope="module")
def secure_up(deployment):
    """`imubus up --secure` on the simulator, with its output; yields (process, endpoint)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--secure", str(deployment), "--device", DEVICE,
                             "--zenoh-port", str(port), "--viz", "none", "--duration", "120", "--print-period", "0.5",
                             "--algorithm", "inertial"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    endpoint = f"tls/localhost:{port}"
    try:
        wait_until(lambda: proc.poll() is not None or not refused(client_config(deployment, "monitor", endpoint)),
                   30, what="the secure router")
        yield proc, endpoint
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)


def _attitude_rate(sess, seconds: float = 2.0) -> float:
    """Attitude samples per second a session receives, over `seconds`."""
    key = keys.attitude(DEVICE, "inertial")
    c = Counter(sess, key)
    time.sleep(seconds)  # a rate needs a span of time to count over
    c.sub.undeclare()
    return c.count(key) / seconds


def test_a_monitor_looks_at_the_secured_bus_with_the_introspection_commands(deployment, secure_up):
    _, endpoint = secure_up
    monitor = ["--zenoh-config", str(deployment / "monitor.json5"), "--zenoh-connect", endpoint]

    def imubus(*argv):
        return subprocess.run([sys.executable, "-m", "imubus", *argv, *monitor], capture_output=True, text=True,
                              timeout=60)

    def states():
        ls = imubus("ls", "--device", DEVICE)
        assert ls.returncode == 0, ls.stderr
        return {line.split()[1]: line.split()[2] for line in ls.stdout.splitlines()[1:]}
    # The first test of the deployment: its pipeline may still be starting. up, the supervisor, is listed too.
    wait_until(lambda: states() == {"acquire": "running", "calibrate": "running", "fuse": "running", "up": "running"},
               60, interval=0.5, what="ls listing the pipeline running")
    check = imubus("check", f"imu/{DEVICE}/**", "--seconds", "2")
    assert check.returncode == 0 and len(check.stdout.splitlines()) == 4, check.stdout + check.stderr
    echo = imubus("echo", keys.attitude(DEVICE, "*"), "--count", "5", "--json")
    assert echo.returncode == 0 and len(echo.stdout.splitlines()) == 5, echo.stderr


def test_roles_are_enforced_by_the_router(deployment, secure_up):
    proc, endpoint = secure_up
    port = endpoint.rsplit(":", 1)[1]
    monitor = zenoh.open(client_config(deployment, "monitor", endpoint))
    admin = zenoh.open(client_config(deployment, "admin", endpoint))
    try:
        attitude = keys.attitude(DEVICE, "inertial")
        seen = Counter(admin, f"imu/{DEVICE}/**")
        wait_until(lambda: seen.count(attitude) > 50 or proc.poll() is not None, 40, what="attitude at the admin")
        assert proc.poll() is None, proc.communicate()[1][-3000:]

        # Unauthenticated: plain TCP, TLS without credentials, a wrong password.
        plain = zenoh.Config()
        plain.insert_json5("mode", '"client"')
        plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        assert refused(plain)
        no_credentials = client_config(deployment, "monitor", endpoint)
        no_credentials.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None}))
        assert refused(no_credentials)
        assert refused(client_config(deployment, "monitor", endpoint, user="monitor", password="wrong"))
        assert refused(client_config(deployment, "monitor", endpoint, user="admin", password="guessed"))

        # A monitor reads...
        assert _attitude_rate(monitor) > 0.8 * RATE_HZ
        # ...and its puts reach nobody (it sees them itself, locally: the admin session is the judge).
        for key in (keys.raw(DEVICE), attitude, keys.status(DEVICE, "acquire")):
            monitor.put(key, b"fake")
        time.sleep(0.5)  # let anything that got through arrive
        assert b"fake" not in seen.payloads

        # A monitor cannot start a zero-rate measurement; an admin can.
        zero = keys.calibration_zero_rate(DEVICE)
        assert [r for r in monitor.get(zero, timeout=2.0) if r.ok] == []
        replies = [json.loads(r.ok.payload.to_bytes()) for r in admin.get(zero, timeout=5.0) if r.ok]
        assert [r["state"] for r in replies] == ["measuring"]
        # Both may read the calibration in force.
        assert [r for r in monitor.get(keys.calibration(DEVICE), timeout=5.0) if r.ok]
    finally:
        monitor.close()
        admin.close()


def test_a_flood_and_a_forged_status_do_not_stop_the_pipeline(deployment, secure_up):
    proc, endpoint = secure_up
    insider = zenoh.open(client_config(deployment, "pipeline", endpoint))  # even with the pipeline's role
    monitor = zenoh.open(client_config(deployment, "monitor", endpoint))
    try:
        wait_until(lambda: _attitude_rate(monitor, 0.5) > 0, 40, what="attitude")
        forged = {"service": "acquire", "device": DEVICE, "state": "running", "pid": os.getpid(),
                  "detail": {"source": "serial", "state": "disconnected", "outage_s": 99.0}}
        insider.put(keys.status(DEVICE, "acquire"), json.dumps(forged))
        insider.put(keys.raw(DEVICE), b"\0" * (26 * 1024 * 1024))  # refused at the router, and by every receiver
        assert _attitude_rate(monitor, 3.0) > 0.9 * RATE_HZ
    finally:
        insider.close()
        monitor.close()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "disconnected" not in out  # the forged link state was not printed
    assert "ignored 1 status reports that none of its services signed" in err


def test_on_the_open_bus_a_flood_and_a_forged_status_are_dropped_too(rendezvous):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--device", DEVICE, "--zenoh-port", str(port),
                             "--viz", "none", "--duration", "60", "--print-period", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    wait_until(lambda: proc.poll() is not None or not refused(config), 30, what="up's rendezvous")
    sess = zenoh.open(config)
    try:
        wait_until(lambda: _attitude_rate(sess, 0.5) > 0 or proc.poll() is not None, 40, what="attitude")
        forged = {"service": "acquire", "device": DEVICE, "state": "running",
                  "detail": {"source": "serial", "state": "disconnected", "outage_s": 99.0}}
        sess.put(keys.status(DEVICE, "acquire"), json.dumps(forged))
        for mib in (5, 26):  # over the limit; what Zenoh delivers of them is refused unread
            sess.put(keys.raw(DEVICE), b"\0" * (mib * 1024 * 1024))
        assert _attitude_rate(sess, 3.0) > 0.9 * RATE_HZ  # not silenced
        status = {}
        sub = sess.declare_subscriber(keys.status(DEVICE, "calibrate"),
                                      lambda s: status.update(json.loads(s.payload.to_bytes())))
        wait_until(lambda: status.get("counters", {}).get("dropped_decode"), 10, what="the flood counted")
        sub.undeclare()
    finally:
        sess.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "disconnected" not in out and "ignored 1 status reports" in err
    assert "over the 4194304-byte limit" in err  # the drop is logged with its reason


# -- two hosts -------------------------------------------------------------------------------------
ROBOT_NS, GROUND_NS = "imubus-test-robot", "imubus-test-ground"
ROBOT_IP, GROUND_IP = "198.18.0.1", "198.18.0.2"  # RFC 2544's range for network tests


def _ip(*argv, check=True):
    return subprocess.run(["ip", *argv], capture_output=True, text=True, check=check, timeout=20)


@pytest.fixture(scope="module")
def two_hosts():
    """Two network namespaces joined by a veth pair, 198.18.0.1 (robot) and 198.18.0.2 (ground)."""
    if os.geteuid() != 0:
        pytest.skip("two hosts need network namespaces: run the tests as root")
    try:
        for ns in (ROBOT_NS, GROUND_NS):
            _ip("netns", "del", ns, check=False)
            _ip("netns", "add", ns)
        _ip("link", "add", "imubus-r0", "type", "veth", "peer", "name", "imubus-g0")
        for ns, link, addr in ((ROBOT_NS, "imubus-r0", ROBOT_IP), (GROUND_NS, "imubus-g0", GROUND_IP)):
            _ip("link", "set", link, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", link)
            _ip("-n", ns, "link", "set", link, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except (OSError, subprocess.CalledProcessError) as e:
        for ns in (ROBOT_NS, GROUND_NS):
            _ip("netns", "del", ns, check=False)
        pytest.skip(f"cannot make network namespaces here: {getattr(e, 'stderr', e)}")
    yield
    for ns in (ROBOT_NS, GROUND_NS):
        _ip("netns", "del", ns, check=False)


GROUND_MONITOR = """
import json, sys, time, zenoh
config = zenoh.Config.from_file(sys.argv[1])
config.insert_json5("connect/endpoints", json.dumps([sys.argv[2]]))
try:
    session = zenoh.open(config)
except zenoh.ZError as e:
    print("refused:", e)
    sys.exit(3)
got = []
session.declare_subscriber(sys.argv[3], lambda s: got.append(len(s.payload)))
deadline = time.monotonic() + 30
while len(got) < 400 and time.monotonic() < deadline:
    time.sleep(0.05)
print(len(got))
session.close()
"""


def test_a_monitor_on_another_host_reads_the_robot_over_tls(two_hosts, tmp_path):
    robot_dir, stranger_dir = tmp_path / "robot", tmp_path / "stranger"
    secure.init(robot_dir, [ROBOT_IP])
    secure.init(stranger_dir, [ROBOT_IP])  # another CA: its certificate chain does not fit the robot's
    port = free_port()
    up = subprocess.Popen(["ip", "netns", "exec", ROBOT_NS, sys.executable, "-m", "imubus", "up", "--secure",
                           str(robot_dir), "--listen", ROBOT_IP, "--zenoh-port", str(port), "--device", DEVICE,
                           "--viz", "none", "--duration", "90", "--print-period", "0"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    endpoint = f"tls/{ROBOT_IP}:{port}"

    def ground(config_dir):
        return subprocess.run(["ip", "netns", "exec", GROUND_NS, sys.executable, "-c", GROUND_MONITOR,
                               str(config_dir / "monitor.json5"), endpoint, keys.attitude(DEVICE, "*")],
                              capture_output=True, text=True, timeout=60)

    try:
        wait_until(lambda: up.poll() is not None or _listening(port), 30, what="the robot's router")
        assert up.poll() is None, up.communicate()[1][-3000:]
        run = ground(robot_dir)
        assert run.returncode == 0 and int(run.stdout.split()[-1]) >= 400, run.stdout + run.stderr
        run = ground(stranger_dir)
        assert run.returncode == 3 and "refused" in run.stdout, run.stdout + run.stderr
    finally:
        up.send_signal(signal.SIGINT)
        out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err[-3000:]
    assert f"secure router on tls/{ROBOT_IP}:{port}" in out


def _listening(port: int) -> bool:
    """Whether something in the robot's namespace listens on the port."""
    run = subprocess.run(["ip", "netns", "exec", ROBOT_NS, "ss", "-ltn"], capture_output=True, text=True)
    return f":{port} " in run.stdout
