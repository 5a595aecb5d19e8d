"""The latency benchmark runs both chains end to end and reports every sample, none lost."""

import argparse
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import latency  # noqa: E402
import zenoh_hop  # noqa: E402


def test_hop_payload_round_trip_and_bad_size():
    records = np.zeros(3, dtype=zenoh_hop.STAMP)
    records["seq"], records["t_host_ns"] = [4, 5, 6], 123
    assert np.array_equal(zenoh_hop.decode(records.tobytes()), records)
    with pytest.raises(ValueError):
        zenoh_hop.decode(b"\0" * 15)  # not a whole number of 16-byte records


def test_rounds_are_pooled_and_seq_counted_per_round():
    # Each round's source starts its seq again: a loss is a hole within a round, not the overlap of two.
    first = (np.arange(100), np.full(100, 1_000_000), {"source": 0.01, "relay": 0.02}, 1.0, None)
    second = (np.delete(np.arange(100), [50, 51]), np.full(98, 3_000_000), {"source": 0.03, "relay": 0.04}, 1.0, None)
    r = latency.Result.of("bare", [first, second])
    assert (r.samples, r.lost) == (198, 2)
    assert r.p50_ms == pytest.approx(1.0) and r.max_ms == pytest.approx(3.0)
    assert r.cpu_us == pytest.approx(0.1 / 198 * 1e6)
    assert r.stages["relay"] == pytest.approx((0.06 / 198 * 1e6, 0.03))  # us a sample, share of a core
    assert r.per_round == [pytest.approx((1.0, 1.0, 0.03 / 100 * 1e6)), pytest.approx((3.0, 3.0, 0.07 / 98 * 1e6))]
    assert latency.Result.of("bare", [first, "no data within 30 s"]).error == "no data within 30 s"
    assert r.hops == ()  # measured without --hops


class Arrivals(latency.Collector):
    """A collector that saw these (arrival ns, seq, latency ns) chunks."""

    def __init__(self, *chunks):
        super().__init__(None)
        self._chunks = [(t, np.array(seq), np.array(lat)) for t, seq, lat in chunks]


def test_each_hop_is_what_it_added_to_the_samples_that_reached_every_key():
    # Sample 2 never reached the middle key and sample 4 reached the last one after the window: both left out.
    first = Arrivals((100, [1, 2, 3, 4], [10, 10, 10, 10]))
    middle = Arrivals((200, [1, 3], [30, 20]), (300, [4], [40]))
    last = Arrivals((400, [1, 2], [60, 70]), (500, [3], [90]), (900, [4], [100]))
    hops = latency.hop_latency([first, middle, last], 0, 600)
    assert hops.tolist() == [[10, 20, 30], [10, 10, 70]]  # samples 1 and 3, ns each hop added
    slow = np.tile([1.0, 1.0, 1.0], (100, 1)) * 1e6
    slow[7] = [1e6, 5e6, 9e6]  # one sample late at two hops: the slowest 1 % is that one
    p50, p99, slowest = latency.hop_figures([(None, None, None, None, slow[:50]), (None, None, None, None, slow[50:])])
    assert p50.tolist() == [1.0, 1.0, 1.0] and slowest.tolist() == [1.0, 5.0, 9.0]
    assert p99[2] > p99[0] == 1.0


def test_the_table_shows_how_far_the_ratio_moved_from_round_to_round():
    pipeline = latency.Result("pipeline", 300, 0, 1.2, 2.0, 3.0, 500.0,
                              per_round=[(1.0, 2.0, 400.0), (1.5, 2.0, 600.0)])  # p50 ms, p99 ms, cpu us
    bare = latency.Result("bare", 300, 0, 1.0, 1.0, 2.0, 400.0, per_round=[(1.0, 1.0, 400.0), (1.0, 1.6, 400.0)])
    args = argparse.Namespace(rate=200.0, seconds=1.0, rounds=2, warmup=0.0, batch=1, together=False)
    ratio, spread = [line.split() for line in latency.table([pipeline, bare], args).splitlines()
                     if line.startswith(("ratio", "  per round"))]
    assert ratio == ["ratio", "1.20x", "2.00x", "1.25x", "(pipeline", "/", "bare)"]
    assert spread == ["per", "round", "p50", "1.00-1.50x", "p99", "1.25-2.00x", "cpu", "1.00-1.50x"]


def test_rounds_take_turns_in_reverse_order_every_other_round(monkeypatch):
    # A drift over the run (a machine slowing down) then weighs on both chains alike.
    runs = []
    monkeypatch.setattr(latency, "measure", lambda group, *_: runs.append([n for n, _ in group]) or ["-"] * len(group))
    latency.measure_rounds([("pipeline", None), ("bare", None)], argparse.Namespace(rounds=3, together=False))
    assert runs == [["pipeline"], ["bare"], ["bare"], ["pipeline"], ["pipeline"], ["bare"]]
    runs.clear()  # --together: both chains in one run each round, the same host minutes
    results = latency.measure_rounds([("pipeline", None), ("bare", None)], argparse.Namespace(rounds=2, together=True))
    assert runs == [["pipeline", "bare"], ["bare", "pipeline"]]
    assert [r.name for r in results] == ["pipeline", "bare"]



def test_a_chain_run_together_with_one_that_failed_says_which_failed():
    running = [("pipeline", [], [], None), ("bare", [], [], None)]
    assert latency.failed(running, "bare", "no data within 30 s") == ["bare failed: no data within 30 s",
                                                                      "no data within 30 s"]


def test_latency_bench_short_run_plain_and_secure():
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "latency.py"), "--rate", "200", "--seconds", "1",
                          "--rounds", "1", "--warmup", "0.5", "--device", "benchtest", "--secure", "--hops"],
                         capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = {m.group(1): m.groups()[1:] for m in
            re.finditer(r"^((?:pipeline|bare)(?:-tls)?)\s+(\d+)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)"
                        r"\s+([\d.]+)$", run.stdout, re.M)}
    assert set(rows) == {"pipeline", "bare", "pipeline-tls", "bare-tls"}, run.stdout
    for name, (samples, lost, p50, p99, peak, cpu) in rows.items():
        assert 150 <= int(samples) <= 250, f"{name}: about 200 samples in 1 s at 200 Hz"
        assert int(lost) == 0, name
        assert 0 < float(p50) <= float(p99) <= float(peak), name
        assert float(cpu) > 0, name
    assert re.search(r"^ratio\s+[\d.]+x\s+[\d.]+x", run.stdout, re.M)
    hops = {m.group(1): [float(v) for v in m.groups()[1:]] for m in re.finditer(
        r"^((?:pipeline|bare)(?:-tls)?)" + r"\s+(-?[\d.]+)" * 9 + "$", run.stdout, re.M)}
    # Three hops of each chain: p50, p99, slowest 1 % (a hop's key can reach this script first: below 0).
    assert set(hops) == set(rows), run.stdout
    for name, (a, b, c, *_) in hops.items():
        assert 0 < a + b + c <= float(rows[name][3]) * 1.5, f"{name}: the hops' medians add up to about the p50"
    assert "unclean exit" not in run.stderr and "did not stop" not in run.stderr


def test_latency_bench_runs_the_chains_together():
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "latency.py"), "--rate", "200", "--seconds", "1",
                          "--rounds", "1", "--warmup", "0.5", "--device", "benchtest", "--together",
                          "--algorithm", "inertial,vqf"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "the chains run together" in run.stdout
    rows = {m.group(1): (int(m.group(2)), int(m.group(3))) for m in
            re.finditer(r"^(pipeline(?:-vqf)?|bare)\s+(\d+)\s+(\d+)\s", run.stdout, re.M)}
    # Three chains on one device name at once, each on its own rendezvous: none sees another's samples.
    assert set(rows) == {"pipeline", "pipeline-vqf", "bare"}, run.stdout
    for name, (samples, lost) in rows.items():
        assert 150 <= samples <= 250 and lost == 0, (name, samples, lost)
    assert re.search(r"pipeline, pipeline-vqf, bare: data flowing", run.stderr), run.stderr[-2000:]


def test_record_bench_short_run():
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "record.py"), "--rates", "1000", "--seconds", "1",
                          "--device", "benchrectest"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = {m.group(1): m.groups()[1:] for m in re.finditer(
        r"^\s+1000\s+(baseline|record)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+(\d+)\s+(\d+)\s+(\S+)$", run.stdout, re.M)}
    assert set(rows) == {"baseline", "record"}, run.stdout
    for who, (samples, us, _, dropped, lost, _) in rows.items():
        assert int(samples) == 1000 and float(us) > 0, who
        assert int(dropped) == 0 and int(lost) == 0, who
    assert re.search(r"^\s+1000\s+ratio\s+[\d.]+x", run.stdout, re.M)
