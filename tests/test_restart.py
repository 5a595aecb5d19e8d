"""A restarted source is told from a loss: RESTART on the first sample of every stream, and every
stage's counters and filters treat it as a discontinuity, not as lost or out-of-order samples."""

import json
import threading

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from conftest import start_service, stop_service, wait_until
from imubus_contract import codec, keys, messages
from imubus_contract.messages import GAP, INPUT_REJECTED, RESTART, Kind
from imubus_contract.sequence import SeqWatch

DEVICE = "restart"
ALGORITHMS = ("starlino", "inertial")


def test_seq_watch_tells_a_restart_from_a_hole():
    w = SeqWatch()
    seen = w.observe(np.array([0, 1, 2]), np.array([RESTART, 0, 0]))
    assert seen.restarts == 0 and seen.missing == 0  # a stream's first sample is its start
    seen = w.observe(np.array([3, 6, 7]), np.zeros(3, np.uint32))
    assert seen.missing == 2 and seen.after_hole.tolist() == [False, True, False]
    seen = w.observe(np.array([0, 1]), np.array([RESTART, 0]))  # announced
    assert seen.restarts == 1 and seen.missing == 0 and seen.restart.tolist() == [True, False]
    seen = w.observe(np.array([0, 1]), np.zeros(2, np.uint32))  # unannounced: seq went back
    assert seen.restarts == 1 and seen.missing == 0
    batch = messages.empty(Kind.CALIBRATED, 3)
    batch["seq"] = [5, 9, 0]
    w.follow(batch)
    assert batch["flags"].tolist() == [GAP, GAP, RESTART]  # 2 -> 5 and 5 -> 9 are holes, 0 a restart


def _reference(last, seq, flags):
    """What a batch shows, step by step in plain Python: (after_hole, restart, missing, restarts)."""
    after_hole, restart, missing, restarts = [], [], 0, 0
    for s, f in zip(seq, flags):
        step = 1 if last is None else s - last
        is_restart = bool(f & RESTART) or step <= 0
        after_hole.append(not is_restart and step > 1)
        restart.append(is_restart)
        missing += step - 1 if after_hole[-1] else 0
        restarts += is_restart and last is not None
        last = s
    return after_hole, restart, missing, restarts


TOP_SEQ = 2**64 - 1  # the largest u8 seq


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.tuples(st.sampled_from([1, 1, 1, 2, 0, -3, "top", "zero"]), st.booleans()),
                         max_size=6), max_size=8))
@example([[(1, False), ("top", False), ("zero", False), (1, False)]])
def test_seq_watch_agrees_with_a_sample_by_sample_reference(batches):
    # Mostly batches that go on by one (the usual case), with holes, steps back, RESTART flags, and the largest
    # seq followed by 0: a step back (in int64 it would look like a step of one).
    w, last, seq = SeqWatch(), None, 100
    for batch in batches:
        seqs, flags = [], []
        for step, flagged in batch:
            seq = TOP_SEQ if step == "top" else 0 if step == "zero" else (seq + step) % 2**64
            seqs.append(seq)
            flags.append(RESTART if flagged else 0)
        seen = w.observe(np.array(seqs, dtype=np.uint64), np.array(flags, dtype=np.uint32))
        after_hole, restart, missing, restarts = _reference(last, seqs, flags)
        assert seen.after_hole.tolist() == after_hole and seen.restart.tolist() == restart
        assert (seen.missing, seen.restarts) == (missing, restarts)
        last = seqs[-1] if seqs else last


def test_a_restarted_acquire_is_a_restart_downstream(rendezvous):
    s = rendezvous.session
    got = {k: [] for k in ("raw", "calibrated", *ALGORITHMS)}
    status, lock = {}, threading.Lock()

    def collect(name):
        def on_sample(sample):
            with lock:
                got[name].append(codec.decode(sample.payload.to_bytes())[1])
        return on_sample

    def on_status(sample):
        report = json.loads(sample.payload.to_string())
        with lock:
            status[report["service"]] = report

    subs = [s.declare_subscriber(keys.raw(DEVICE), collect("raw")),
            s.declare_subscriber(keys.calibrated(DEVICE), collect("calibrated")),
            s.declare_subscriber(keys.status(DEVICE, "*"), on_status)]
    subs += [s.declare_subscriber(keys.attitude(DEVICE, a), collect(a)) for a in ALGORITHMS]
    common = rendezvous.service_args(DEVICE) + ["--status-period", "0.2"]
    services = [start_service("imubus_calibrate", common + ["--zero-rate-window", "0.5"]),
                start_service("imubus_fuse", common + ["--algorithm", ",".join(ALGORITHMS)])]
    try:
        wait_until(lambda: {"calibrate", "fuse"} <= status.keys(), 30, what="calibrate and fuse")
        for run in range(2):
            acquire = start_service("imubus_acquire", common + ["--source", "sim", "--rate", "200"])
            wait_until(lambda: sum(map(len, got["starlino"])) >= 400 * (run + 1), 30,
                       what=f"attitude of acquire's run {run + 1}")
            code, _, err = stop_service(acquire)
            assert code == 0, err[-3000:]
        wait_until(lambda: status["fuse"]["counters"].get("input_restarts") == 1
                   and status["calibrate"]["counters"].get("input_restarts") == 1, 10,
                   what="both stages to count the restart")
    finally:
        for p in services:
            stop_service(p)
        for sub in subs:
            sub.undeclare()
    for name, batches in got.items():
        records = np.concatenate(batches)
        starts = np.flatnonzero(records["flags"] & RESTART)
        assert starts[0] == 0 and len(starts) == 2, (name, starts)  # each run begins flagged
        assert records["seq"][starts[1]] == 0 and records["seq"][starts[1] - 1] > 0, name
        assert not np.any(records["flags"] & GAP), name  # a restart is not a loss
        if name in ALGORITHMS:
            # The filter started again from the new run's accelerometer instead of rejecting its times
            # as going back.
            assert not np.any(records["flags"] & INPUT_REJECTED), name
    for service in ("calibrate", "fuse"):
        assert status[service]["counters"].get("input_missing", 0) == 0, status[service]
    algos = status["fuse"]["detail"]["algorithms"]
    assert all(algos[a]["restarts_on_stream_restart"] == 1 for a in ALGORITHMS), algos
