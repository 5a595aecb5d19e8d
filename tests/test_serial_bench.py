"""The serial benchmark runs end to end: decoder throughput, and a pty run that loses nothing."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_serial_bench_short_run():
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "serial.py"), "--seconds", "2", "--runs", "1",
                          "--rate", "500"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr[-3000:]
    rates = dict(re.findall(r"^(acc_gyro|csv|frame|mavlink)\s+(\d+)\s", run.stdout, re.M))
    assert set(rates) == {"acc_gyro", "csv", "frame", "mavlink"} and all(int(v) > 1000 for v in rates.values())
    m = re.search(r"sent after open (\d+), received (\d+), lost (\d+)", run.stdout)
    assert m and int(m.group(1)) == int(m.group(2)) > 800 and m.group(3) == "0", run.stdout
    jitter = {name: tuple(map(float, vals)) for name, *vals in
              re.findall(r"^(host time after mapping|raw arrival time)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$",
                         run.stdout, re.M)}
    assert len(jitter) == 2
    # The clock mapping takes out the USB bursts: the samples' host times are steadier than their arrivals.
    assert jitter["host time after mapping"][1] <= jitter["raw arrival time"][1]
    assert "no sample lost" in run.stdout
