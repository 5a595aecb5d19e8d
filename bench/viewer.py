"""What the live view costs: bytes and chunks per second sent to a viewer, viz's CPU, and memory over a long run.

  python bench/viewer.py [--rate 1000] [--seconds 30] [--soak 0] [--period 60] [--late-join 20] [--browser]

Runs `imubus up --source sim --viz web` at --rate on free ports (with the Python given by --python, so
another checkout's imubus can be measured the same way). A headless viewer (`rerun URL --save FILE`,
the CLI shipped with rerun-sdk) connects at once and stays for the window: the growth of its file is
what the server sends a viewer, and its chunks are counted from the file afterwards. viz's CPU is its
user + system time over the window (from /proc), its memory its resident set, which includes the rerun
gRPC server and the history it keeps for late viewers (it runs inside viz). --soak SECONDS keeps the
pipeline running after the window and prints viz's memory (and the headless browser's, with --browser)
every --period seconds: bounded means flat. --late-join SECONDS connects a second headless viewer after
that long and prints how long it took to hold data within 2 s of live. --browser also opens the web
viewer in headless Chromium (bench/cdp.py) and prints how far behind live the data it holds is.
"""

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.append(str(HERE))  # for cdp.py, after the installed packages


def free_port() -> int:
    """A TCP port that was free a moment ago on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> list[int]:
    """Direct children of a process."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    return out


def cmdline(pid: int) -> str:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return f.read().replace(b"\0", b" ").decode()


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident memory of a process, MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1000
    return 0.0


def rerun_exe(python: str) -> str:
    """The rerun CLI shipped in the rerun-sdk wheel of that Python."""
    out = subprocess.run([python, "-c", "import rerun_cli, os; print(os.path.dirname(rerun_cli.__file__))"],
                         capture_output=True, text=True, check=True).stdout.strip()
    return os.path.join(out, "rerun")


def headless_viewer(exe: str, grpc_port: int, path: Path) -> subprocess.Popen:
    """A viewer without a window: it saves what the server sends it."""
    return subprocess.Popen([exe, f"rerun+http://127.0.0.1:{grpc_port}/proxy", "--save", str(path),
                             "--port", str(free_port())], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def chunk_times(path: Path) -> list[tuple[int, int]]:
    """(newest host_time in ns, bytes) of each data chunk in a .rrd, in file order (readable while written)."""
    import rerun as rr

    out = []
    try:
        for chunk in rr.chunk.RrdReader(str(path)).stream():
            if chunk.is_static or "host_time" not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            out.append((max(t.value for t in batch.column("host_time")), batch.nbytes))
    except Exception:  # a file still being written ends mid-chunk
        pass
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--python", default=sys.executable, help="the Python whose imubus to measure")
    p.add_argument("--rate", type=float, default=1000.0, help="IMU sample rate, Hz")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds before the window starts")
    p.add_argument("--seconds", type=float, default=30.0, help="measurement window, s")
    p.add_argument("--soak", type=float, default=0.0, help="keep running this long after the window, s")
    p.add_argument("--period", type=float, default=60.0, help="memory print period during the soak, s")
    p.add_argument("--late-join", type=float, default=0.0, metavar="SECONDS",
                   help="connect a second headless viewer this long after the start")
    p.add_argument("--browser", action="store_true", help="also watch the web viewer in headless Chromium")
    p.add_argument("--extra", default="", help="more words for imubus up, e.g. '--display-rate 60'")
    args = p.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="imubus-bench-viewer-"))
    web, grpc = free_port(), free_port()
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp))  # the rerun CLI's analytics stay off
    (tmp / "rerun").mkdir()
    (tmp / "rerun" / "analytics.json").write_text('{"analytics_enabled": false, "analytics_id": "", "metadata": {}}')
    up = subprocess.Popen([args.python, "-m", "imubus", "up", "--source", "sim", "--rate", str(args.rate), "--viz",
                           "web", "--web-port", str(web), "--grpc-port", str(grpc), "--zenoh-port", str(free_port()),
                           "--print-period", "0", *args.extra.split()], stdout=subprocess.PIPE,
                          stderr=subprocess.DEVNULL, text=True, env=env)
    exe = rerun_exe(args.python)
    viewers, browser = [], None
    try:
        for line in up.stdout:
            if "open http://" in line:
                url = line.split()[1]
                break
        else:
            print("imubus up ended before its viewer was up", file=sys.stderr)
            return 1
        viz = next(c for c in children(up.pid) if "imubus_viz" in cmdline(c))
        first = tmp / "first.rrd"
        viewers.append(headless_viewer(exe, grpc, first))
        start = time.monotonic()
        time.sleep(args.warmup)
        t0_ns, size0, cpu0, wall0 = time.time_ns(), first.stat().st_size, cpu_s(viz), time.monotonic()
        time.sleep(args.seconds)
        t1_ns, size1, cpu1, wall1 = time.time_ns(), first.stat().st_size, cpu_s(viz), time.monotonic()
        viewers[0].send_signal(signal.SIGINT)  # a finished file reads whole
        viewers[0].wait(timeout=20)
        chunks = [c for c in chunk_times(first) if t0_ns <= c[0] < t1_ns]
        span = wall1 - wall0
        print(f"rate {args.rate:g} Hz, window {span:.0f} s: to a viewer {(size1 - size0) / span / 1000:.1f} kB/s, "
              f"{len(chunks) / span:.1f} chunks/s; viz CPU {100 * (cpu1 - cpu0) / span:.0f}% of a core, "
              f"RSS {rss_mb(viz):.0f} MB", flush=True)
        if args.browser:
            import cdp

            browser = cdp.Browser(cdp.find_chromium(), free_port(), 1280, 720).connect()
            browser.open(url)
        if args.late_join:
            time.sleep(max(0.0, args.late_join - (time.monotonic() - start)))
            late = tmp / "late.rrd"
            joined_ns, joined = time.time_ns(), time.monotonic()
            viewers.append(headless_viewer(exe, grpc, late))
            while time.monotonic() - joined < 120:
                if late.exists() and any(t >= joined_ns - 2e9 for t, _ in chunk_times(late)):
                    print(f"late viewer (after {args.late_join:g} s): data within 2 s of live after "
                          f"{time.monotonic() - joined:.1f} s", flush=True)
                    break
                time.sleep(0.2)
            else:
                print("late viewer: no data within 2 s of live after 120 s", flush=True)
        end = time.monotonic() + args.soak
        while time.monotonic() < end:
            time.sleep(min(args.period, max(0.0, end - time.monotonic())))
            line = f"t {time.monotonic() - start:6.0f} s: viz RSS {rss_mb(viz):.0f} MB, CPU {cpu_s(viz):.0f} s"
            if browser is not None:
                line += f", browser PSS {browser.memory_bytes() / 1e6:.0f} MB"
                try:
                    lag = browser.live_lag_s()
                    line += ", browser: no data yet" if lag is None else \
                        f", browser {lag[0]:.2f} s behind live (time cursor {lag[1]:.2f} s behind its data)"
                except TimeoutError:
                    line += ", browser: the page did not answer within 10 s"
            print(line, flush=True)
        return 0
    finally:
        if browser is not None:
            browser.close()
        for v in viewers:
            if v.poll() is None:
                v.send_signal(signal.SIGINT)
        up.send_signal(signal.SIGINT)
        for proc in [*viewers, up]:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


if __name__ == "__main__":
    raise SystemExit(main())
