"""`imubus up`: its arguments checked by each service's own parser before anything starts, and a stop
at any moment of the start-up is a clean stop."""

import signal
import subprocess
import sys
import time

import pytest

from conftest import free_port, stop_service, wait_until_holding_stops
from imubus import up
from imubus.cli import build_parser
from imubus_fuse.cli import DEFAULT_ALGORITHM

UP = [sys.executable, "-m", "imubus", "up"]


@pytest.mark.parametrize("extra, needle", [
    (["--duration", "-1"], "argument --duration: must be a positive number, got '-1'"),
    (["--duration", "0"], "argument --duration: must be a positive number, got '0'"),
    (["--rate", "0"], "argument --rate: must be a positive number, got '0'"),
    (["--profile", "nosuch"], "calibrate: unknown profile 'nosuch'"),
    (["--algorithm", "nope"], "fuse: argument --algorithm: invalid choice: 'nope'"),
    (["--param", "nosuch=1"], "fuse: inertial: unknown parameter 'nosuch'"),
    (["--source", "serial"], "acquire: --source serial needs --port PORT"),
    (["--source", "serial", "--port", "/dev/null", "--format", "csv", "--columns", "ax,zz"],
     "acquire: unknown column name(s) 'zz'"),
    (["--viz", "save"], "viz: --mode save needs --rrd PATH"),
    (["--web-port", "0"], "argument --web-port: a port number lies in 1..65535, got 0"),
    (["--calibration", "/nonexistent.toml"], "calibrate: /nonexistent.toml: cannot read the calibration"),
    (["--record", "/tmp/out.txt"], "record: /tmp/out.txt: a recording's name ends in .mcap"),
    (["--record", "/nonexistent/out.mcap"], "record: /nonexistent/out.mcap: there is no directory /nonexistent"),
    (["--compression", "lz4", "--max-size", "1000000"], "--compression, --max-size needs --record OUT.mcap"),
])
def test_bad_arguments_are_refused_before_anything_starts(extra, needle):
    started = time.monotonic()
    proc = subprocess.run([*UP, "--zenoh-port", str(free_port()), "--viz", "none", *extra],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert "started on device" not in proc.stderr + proc.stdout  # no service ran
    assert time.monotonic() - started < 20


def _plan(*argv):
    """The children's command lines `up` would start (the plan, not the processes)."""
    return dict(up.plan(build_parser().parse_args(["up", *argv])))


def test_children_get_their_own_defaults_and_only_what_was_given(monkeypatch):
    monkeypatch.setenv("IMUBUS_DEVICE", "from-env")
    plan = _plan()
    assert plan["acquire"][plan["acquire"].index("--device") + 1] == "from-env"  # as every service reads it
    assert "--rate" not in plan["acquire"] and "--algorithm" not in plan["fuse"]  # the services' own defaults
    plan = _plan("--rate", "500", "--algorithm", "starlino,vqf", "--param", "starlino.w_gyro=5",
                 "--param", "vqf.tau_acc=2", "--profile-option", "acc_range_g=4", "--skip-zero-rate")
    assert plan["acquire"][:2] == ["--rate", "500.0"]
    assert plan["fuse"][:6] == ["--algorithm", "starlino,vqf", "--param", "starlino.w_gyro=5",
                                "--param", "vqf.tau_acc=2"]
    assert plan["calibrate"][:3] == ["--profile-option", "acc_range_g=4", "--skip-zero-rate"]
    up.check(up.plan(build_parser().parse_args(["up", "--rate", "500"])))  # what it passes on, they accept


def test_the_recorder_is_a_consumer_started_first_and_stopped_last(tmp_path):
    assert "record" not in _plan()
    plan = up.plan(build_parser().parse_args(["up", "--record", str(tmp_path / "r.mcap"), "--max-duration", "60"]))
    names = [name for name, _ in plan]
    assert names[-1] == "record" and names[0] == "acquire"  # started in reverse order, acquire once it is alive
    argv = dict(plan)["record"]
    assert argv[:3] == ["--max-duration", "60.0", str(tmp_path / "r.mcap")]
    up.check(plan)  # what it passes on, the recorder accepts


def test_the_default_algorithm_is_the_recommended_one():
    assert DEFAULT_ALGORITHM == "inertial"
    assert build_parser().parse_args(["up"]).algorithm == DEFAULT_ALGORITHM  # the progress line follows it too


# From its entry module's first line on: before that the interpreter itself is still starting, and no
# program can catch a signal then (the default action, exit by SIGTERM, is then the clean one).
@pytest.mark.parametrize("delay_s", [0.0, 0.25, 0.65, 1.35, 2.35])
def test_sigterm_at_any_moment_of_the_start_up_is_a_clean_stop(delay_s):
    proc = subprocess.Popen([*UP, "--zenoh-port", str(free_port()), "--viz", "none", "--duration", "60",
                             "--print-period", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until_holding_stops(proc)
    time.sleep(delay_s)  # the moment of the stop; every moment must give the same clean result
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=40)
    assert proc.returncode == 0, err[-3000:]
    assert "Traceback" not in err and "unclean exit" not in err, err[-3000:]
    assert "stopped cleanly" in out, out


@pytest.mark.parametrize("module", ["imubus_fuse", "imubus_calibrate", "imubus_acquire", "imubus_viz"])
def test_a_service_stopped_while_it_imports_exits_cleanly(module, rendezvous):
    proc = subprocess.Popen([sys.executable, "-m", module, *rendezvous.service_args(), "--zenoh-listen", "none"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    imported = wait_until_holding_stops(proc)
    code, _, err = stop_service(proc)
    assert not imported, "stops were held only once the imports were done"
    assert code == 0 and "Traceback" not in err, err[-3000:]
