"""End to end: `imubus up` on the simulator, real processes and sessions, fused attitude vs truth."""

import re
import subprocess
import sys
import threading

import numpy as np
import zenoh

from conftest import free_port, peer_config
from imubus_contract import codec, keys
from imubus_contract.frames import angle_between
from imubus_contract.messages import Kind

DEVICE = "e2e"
RUN_S = 14.0
# Bounds on the seed's filter (wGyro = 10) while the device rests or turns slowly with no
# linear acceleration: the gravity direction it reports is within these of the simulator's.
REST_SLOW_P95_DEG = 1.5
REST_SLOW_MAX_DEG = 3.0
SLOW_RATE_DPS = 30.0
ONE_G_TOL = 0.05


def _collect(session: zenoh.Session):
    got = {Kind.CALIBRATED: [], Kind.ATTITUDE: [], Kind.TRUTH: []}
    lock = threading.Lock()

    def on_sample(sample):
        kind, batch = codec.decode(sample.payload.to_bytes())
        with lock:
            got[kind].append(batch)

    subs = [session.declare_subscriber(k, on_sample) for k in
            (keys.calibrated(DEVICE), keys.attitude(DEVICE, "starlino"), keys.truth(DEVICE))]
    return got, subs


def _by_seq(batches):
    records = np.concatenate(batches)
    return {int(s): r for s, r in zip(records["seq"], records)}


def test_pipeline_follows_the_truth_and_stops_cleanly(tmp_path):
    port = free_port()
    rrd = tmp_path / "out.rrd"
    # The test's own peer joins through the supervisor's rendezvous, like any service.
    session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    got, subs = _collect(session)
    proc = subprocess.run(
        [sys.executable, "-m", "imubus", "up", "--source", "sim", "--algorithm", "starlino", "--device", DEVICE,
         "--zenoh-port", str(port),
         "--duration", str(RUN_S), "--rrd", str(rrd), "--viz", "save", "--print-period", "0"],
        capture_output=True, text=True, timeout=RUN_S + 60)
    for s in subs:
        s.undeclare()
    session.close()
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "all 4 services stopped cleanly" in proc.stdout

    cal, att, truth = (_by_seq(got[k]) for k in (Kind.CALIBRATED, Kind.ATTITUDE, Kind.TRUTH))
    seqs = sorted(set(cal) & set(att) & set(truth))
    assert len(seqs) > 5 * 200, f"only {len(seqs)} samples made it through the whole pipeline"
    # No sample is lost between calibrate and fuse once both run.
    att_seqs = sorted(att)
    assert att_seqs == list(range(att_seqs[0], att_seqs[-1] + 1))

    est = np.array([att[s]["rest"] for s in seqs])
    true_up = np.array([truth[s]["up"] for s in seqs])
    acc = np.array([cal[s]["acc"] for s in seqs])
    assert np.all(np.isfinite(est)) and np.allclose(np.linalg.norm(est, axis=1), 1, atol=1e-9)

    # Rest and slow motion: the true rate below SLOW_RATE_DPS and |acc| within ONE_G_TOL of 1 g,
    # for the whole preceding half second (the filter's memory).
    rate = np.degrees(angle_between(true_up[1:], true_up[:-1])) * 200.0
    calm = (np.r_[0.0, rate] < SLOW_RATE_DPS) & (np.abs(np.linalg.norm(acc, axis=1) / 9.80665 - 1) < ONE_G_TOL)
    window = 100
    calm_run = np.convolve(calm.astype(int), np.ones(window, int), "full")[:len(calm)] == window
    err = np.degrees(angle_between(est, true_up))
    assert calm_run.sum() > 400, f"only {calm_run.sum()} calm samples to judge"
    p95, worst = np.percentile(err[calm_run], 95), err[calm_run].max()
    print(f"fused vs truth at rest/slow motion: p95 {p95:.2f}°, max {worst:.2f}° over {calm_run.sum()} samples; "
          f"overall p95 {np.percentile(err, 95):.2f}°")
    assert p95 < REST_SLOW_P95_DEG and worst < REST_SLOW_MAX_DEG

    # Nothing acquire produced was lost on the way to the viewer's file.
    published = int(re.search(r"acquire: stopped: \{'samples_published': (\d+)", proc.stderr).group(1))
    from imubus_viz.rrd import summary
    rows = summary(rrd)
    for entity in ("raw", "calibrated/acc", "attitude/starlino/pose", "truth/pose"):
        assert rows.get(entity) == published, (entity, rows.get(entity), published)
