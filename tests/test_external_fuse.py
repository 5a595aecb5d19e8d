"""Fusion services written outside imubus join a pipeline run by `imubus up`: the Python example (imubus_contract and
eclipse-zenoh only) and the Rust one (the `zenoh` crate and docs/contract.md only), each checked against the contract
and against the built-in filter on the same samples."""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import EXTERNAL_FUSE, REPO, free_port, peer_config, wait_until
from imubus_contract import codec, keys
from imubus_contract.frames import angle_between

DEV = "ext"
BUILT_IN = "inertial"
SAMPLES = 1600  # of each stream, 8 s at 200 Hz
# The examples' complementary filter (tau 0.5 s) against inertial on the same samples of the simulator: measured
# 0.1° median and 1.0° p95 apart (differing most in fast turns and under linear acceleration); bounds with room.
MEDIAN_DEG = 0.5
P95_DEG = 3.0
RUST = REPO / "examples" / "external_fuse" / "rust"
RUST_TARGET = Path(os.environ.get("IMUBUS_RUST_TARGET_DIR", Path.home() / ".cache" / "imubus" / "external-fuse-rust"))
RUST_BUILD_S = float(os.environ.get("IMUBUS_RUST_BUILD_TIMEOUT", "1200"))  # a first build: 14 min on 2 busy cores


def _imubus(*argv, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "imubus", *argv], capture_output=True, text=True, timeout=timeout)


def _alongside(command: list[str], name: str) -> dict:
    """Run `imubus up` and the external service `command` on its rendezvous; what the test saw and printed."""
    port = free_port()
    zenoh_args = ["--zenoh-connect", f"tcp/127.0.0.1:{port}", "--zenoh-listen", "tcp/127.0.0.1:0"]
    session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    got = {BUILT_IN: {}, name: {}, "truth": {}}
    lock = threading.Lock()

    def collect(stream):
        def on_sample(sample):
            _, batch = codec.decode(sample.payload.to_bytes())
            with lock:
                got[stream].update((int(r["seq"]), r) for r in batch)
        return on_sample

    subs = [session.declare_subscriber(keys.attitude(DEV, BUILT_IN), collect(BUILT_IN)),
            session.declare_subscriber(keys.attitude(DEV, name), collect(name)),
            session.declare_subscriber(keys.truth(DEV), collect("truth"))]
    up = subprocess.Popen([sys.executable, "-m", "imubus", "up", "--source", "sim", "--algorithm", BUILT_IN,
                           "--device", DEV, "--zenoh-port", str(port), "--viz", "none", "--print-period", "0",
                           "--duration", "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    theirs = subprocess.Popen([*command, "--device", DEV, "--name", name, *zenoh_args], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    seen = {}
    try:
        def enough():
            with lock:
                return min(len(got[BUILT_IN]), len(got[name])) >= SAMPLES or up.poll() is not None \
                    or theirs.poll() is not None
        wait_until(enough, 60, what=f"{SAMPLES} samples of {BUILT_IN} and {name}")
        assert up.poll() is None and theirs.poll() is None, theirs.stderr.read() if theirs.poll() else up.stderr.read()
        seen["check"] = _imubus("check", keys.attitude(DEV, name), "--seconds", "3", *zenoh_args)
        seen["ls"] = _imubus("ls", "--device", DEV, *zenoh_args)
    finally:
        for proc in (theirs, up):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        seen["theirs"] = (theirs.wait(20), *theirs.communicate())
        seen["up"] = (up.wait(30), *up.communicate())
        for s in subs:
            s.undeclare()
        session.close()
    seen["got"] = got
    return seen


def _judge(seen: dict, name: str) -> None:
    code, _, err = seen["theirs"]
    assert code == 0, err[-3000:]
    assert seen["up"][0] == 0, seen["up"][2][-3000:]
    check = seen["check"]
    assert check.returncode == 0 and check.stdout.strip().endswith(": OK"), check.stdout + check.stderr
    row = next((line for line in seen["ls"].stdout.splitlines() if line.split()[1:3] == [name, "running"]), None)
    assert row, seen["ls"].stdout + seen["ls"].stderr
    got = seen["got"]
    seqs = sorted(set(got[BUILT_IN]) & set(got[name]) & set(got["truth"]))
    assert len(seqs) > SAMPLES // 2, len(seqs)
    theirs = np.array([got[name][s]["rest"] for s in seqs])
    ours = np.array([got[BUILT_IN][s]["rest"] for s in seqs])
    truth = np.array([got["truth"][s]["up"] for s in seqs])
    apart = np.degrees(angle_between(theirs, ours))
    off_truth = np.degrees(angle_between(theirs, truth))
    print(f"{name} vs {BUILT_IN} over {len(seqs)} samples: median {np.median(apart):.2f}°, p95 "
          f"{np.percentile(apart, 95):.2f}°; vs truth median {np.median(off_truth):.2f}°, p95 "
          f"{np.percentile(off_truth, 95):.2f}°")
    assert np.median(apart) < MEDIAN_DEG and np.percentile(apart, 95) < P95_DEG


def test_the_python_example_joins_a_pipeline_and_agrees_with_the_built_in():
    name = "external_py"
    seen = _alongside([sys.executable, str(EXTERNAL_FUSE), "--status-period", "0.5"], name)
    _judge(seen, name)


def _rust_binary() -> Path:
    """The Rust example, built (once) outside the repository; pytest.skip, saying why, where it cannot be."""
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.skip("cargo is not installed: the Rust example is not built (https://rustup.rs, then run the tests again)")
    if RUST_BUILD_S <= 0:
        pytest.skip("IMUBUS_RUST_BUILD_TIMEOUT=0: the Rust example is not built")
    binary = RUST_TARGET / "release" / "imubus-external-fuse"
    if not binary.exists() and os.environ.get("IMUBUS_BUILD_RUST") != "1":
        # A first build takes about a quarter of an hour on two cores: too long for the suite to do unasked.
        pytest.skip(f"the Rust example is not built in {RUST_TARGET}: `make rust-example` builds it (about 15 "
                    "minutes the first time), or IMUBUS_BUILD_RUST=1 lets this test build it")
    env = {**os.environ, "CARGO_TARGET_DIR": str(RUST_TARGET)}
    started = time.monotonic()
    try:
        build = subprocess.run([cargo, "build", "--release", "--locked", "--manifest-path", str(RUST / "Cargo.toml")],
                               capture_output=True, text=True, timeout=RUST_BUILD_S, env=env)
    except subprocess.TimeoutExpired:
        pytest.skip(f"the Rust example's build took more than {RUST_BUILD_S:.0f} s (IMUBUS_RUST_BUILD_TIMEOUT); what "
                    f"it compiled is kept in {RUST_TARGET}, so the next run resumes it")
    if build.returncode != 0:
        last = (build.stderr.strip().splitlines() or ["no output"])[-1]
        pytest.skip(f"the Rust example did not build (crates.io unreachable, or an old toolchain?): {last}")
    print(f"Rust example built in {time.monotonic() - started:.1f} s")
    return binary


@pytest.mark.timeout(RUST_BUILD_S + 180)
def test_the_rust_example_joins_a_pipeline_and_agrees_with_the_built_in():
    binary = _rust_binary()
    name = "external_rust"
    seen = _alongside([str(binary)], name)
    _judge(seen, name)
    assert "stopped: {" in seen["theirs"][2]  # its clean exit: its final report sent, its session closed


def test_the_rust_example_refuses_a_bad_option_in_one_line():
    binary = RUST_TARGET / "release" / "imubus-external-fuse"
    if not binary.exists():
        pytest.skip(f"the Rust example is not built in {RUST_TARGET} (see the test above)")
    out = subprocess.run([str(binary), "--device", "a/b"], capture_output=True, text=True, timeout=10)
    assert out.returncode == 2 and out.stderr.startswith("imubus-external-fuse: error: invalid device \"a/b\"")
    assert len(out.stderr.splitlines()) == 1
