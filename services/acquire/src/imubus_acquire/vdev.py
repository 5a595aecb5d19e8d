"""imubus-vdev: a virtual serial IMU on a pseudo-terminal, with injected faults and replugs.

It writes the simulator's samples (or a recording's) in any wire format to the master side of
a pty and points a stable symlink at the slave side, so a reader opens one path and finds the
device again after each simulated unplug. Writes never block: when the reader falls behind and
the pty's buffer is full, whole samples are dropped and counted, as a real device's full
transmit buffer would. Its output can also stall (held back, then flushed in one write, with more
samples than the stall lasted if asked), and it can be a device without a clock.
"""

import argparse
import fcntl
import json
import logging
import math
import os
import random
import sys
import termios
import threading
import time
import tty
from collections import Counter
from pathlib import Path

import numpy as np

from imubus_contract import csvio, stopping
from imubus_contract.service import ArgumentParser, HelpFormatter

from .board import BoardParams, readings
from .formats import make_encoder
from .formats.base import Encoder, Frame
from .formats.csv_counts import DEFAULT_COLUMNS
from .motion import G0
from .sim import Simulator

DEFAULT_LINK = "/tmp/imubus-vdev"
NO_CLOCK_FORMATS = ("acc_gyro", "csv")  # the formats whose time field is optional
RECORDING_COLUMNS = ["t", "AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ"]
BLOCK_S = 0.1  # samples are simulated this much at a time, then sent on their schedule
UART_BUFFER = 256  # bytes a baud-limited device can queue before it drops a sample
DRAIN_S = 1.0  # at exit, wait this long at most for the reader to take what was sent
DRAIN_STALL_S = 0.1  # ... and stop waiting when it takes nothing for this long
MAX_GARBAGE = 32  # bytes in one burst of garbage
HEARTBEAT_S = 1.0  # a MAVLink device interleaves a HEARTBEAT this often

log = logging.getLogger("imubus.vdev")


# -- what the device says -------------------------------------------------------------------------
class SimSamples:
    """Frames from the simulated Acc_Gyro board: five ADC counts, or SI readings for mavlink."""

    def __init__(self, rate_hz: float, seed: int, si: bool):
        self.sim = Simulator(rate_hz, seed)
        self.rate_hz = rate_hz
        self.si = si

    def block(self, n: int) -> tuple[np.ndarray, list[tuple[int, ...]]]:
        """The next n samples: their times (s from the first) and their counts."""
        raw, _ = self.sim.next_batch(n, 0)
        t = raw["t_sensor_ns"] / 1e9
        if not self.si:
            return t, [tuple(c) for c in raw["counts"][:, :5].tolist()]
        state = self.sim.motion.at(t)
        acc_g, _ = readings(state.q, state.omega, state.acc)
        return t, si_counts(acc_g * G0, state.omega)


class RecordingSamples:
    """Frames from a recording of ADC counts (t,AdcRx,...,AdcGyroYZ), repeated end to end."""

    def __init__(self, path: str, si: bool, params: BoardParams = BoardParams()):
        cols = csvio.read_columns(path, RECORDING_COLUMNS)
        csvio.check_time(path, cols["t"])
        self.t = cols["t"] - cols["t"][0]
        counts = np.column_stack([cols[c] for c in RECORDING_COLUMNS[1:]])
        if not np.all(np.isfinite(counts)) or np.any(counts != np.rint(counts)):
            raise csvio.CsvError(f"{path}: the ADC columns must hold integer counts")
        self.counts = counts.astype(np.int64)
        self.si = si
        self.params = params
        steps = np.diff(self.t)
        self.period_s = float(np.median(steps)) if len(steps) else 0.01
        self.rate_hz = 1.0 / self.period_s
        self._next = 0

    def block(self, n: int) -> tuple[np.ndarray, list[tuple[int, ...]]]:
        """The next n samples: their times (s from the first) and their counts."""
        idx = (self._next + np.arange(n)) % len(self.t)
        repeat = (self._next + np.arange(n)) // len(self.t)
        span = self.t[-1] + self.period_s
        t = self.t[idx] + repeat * span
        self._next += n
        counts = self.counts[idx]
        if not self.si:
            return t, [tuple(c) for c in counts.tolist()]
        acc, gyro = adc_to_si(counts, self.params)
        return t, si_counts(acc, gyro)


def adc_to_si(counts: np.ndarray, p: BoardParams) -> tuple[np.ndarray, np.ndarray]:
    """The board's five ADC counts (n, 5) to specific force, m/s², and body rate, rad/s (no z gyro)."""
    volts = np.asarray(counts, dtype=float) * p.vref_v / p.adc_max
    acc = (volts[:, :3] - p.acc_zero_g_v) / p.acc_sensitivity_v_per_g * G0
    rates = (volts[:, 3:5] - np.asarray(p.gyro_zero_rate_v)) / (p.gyro_sensitivity_v_per_dps * p.gyro_invert)
    gyro = np.radians(np.column_stack([rates[:, 1], -rates[:, 0], np.zeros(len(rates))]))  # wx = RateAyz, wy = -RateAxz
    return acc, gyro


def si_counts(acc_ms2: np.ndarray, gyro_rads: np.ndarray) -> list[tuple[int, ...]]:
    """SI readings as the mavlink format's counts: 1e-4 m/s² and 1e-6 rad/s units."""
    values = np.rint(np.column_stack([np.asarray(acc_ms2) * 1e4, np.asarray(gyro_rads) * 1e6])).astype(np.int64)
    return [tuple(v) for v in values.tolist()]


# -- faults -------------------------------------------------------------------------------------------
class Faults:
    """Random faults on the way out: dropped samples, garbage bursts between them, flipped bits."""

    def __init__(self, drop: float = 0.0, garbage: float = 0.0, corrupt: float = 0.0, seed: int = 0):
        self.drop, self.garbage, self.corrupt = drop, garbage, corrupt
        self.rng = random.Random(seed)
        self.counts: Counter[str] = Counter()

    def apply(self, data: bytes) -> bytes | None:
        """The bytes to send for one encoded sample (None: drop it)."""
        rng = self.rng
        if self.drop and rng.random() < self.drop:
            self.counts["dropped"] += 1
            return None
        if self.corrupt and rng.random() < self.corrupt:
            bit = rng.randrange(8 * len(data))
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            data = bytes(flipped)
            self.counts["corrupted"] += 1
        if self.garbage and rng.random() < self.garbage:
            burst = rng.randbytes(rng.randint(1, MAX_GARBAGE))
            self.counts["garbage_bursts"] += 1
            self.counts["garbage_bytes"] += len(burst)
            data = burst + data
        return data


# -- the pseudo-terminal ----------------------------------------------------------------------------
class Pty:
    """One plug-in of the device: a pty whose slave the symlink points at; writes never block."""

    def __init__(self, link: Path):
        self.link = link
        self.master, self.slave = os.openpty()
        # Raw, no echo: otherwise the line discipline would echo input back and buffer lines.
        tty.setraw(self.slave, termios.TCSANOW)
        flags = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.path = os.ttyname(self.slave)
        tmp = link.with_name(f".{link.name}.{os.getpid()}")
        tmp.unlink(missing_ok=True)
        os.symlink(self.path, tmp)
        os.replace(tmp, link)  # atomic: a reader never sees the link missing during a replug
        self._out = bytearray()  # bytes of a sample the pty took only part of

    def send(self, data: bytes) -> bool:
        """Write one sample's bytes; False (nothing written) when the pty is still full."""
        if self._out and not self.flush():
            return False
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            return False
        if n < len(data):
            self._out += data[n:]
        return True

    def send_all(self, data: bytes) -> None:
        """Write bytes that must all go (a flushed buffer): what the pty does not take now goes later."""
        self._out += data
        self.flush()

    def flush(self) -> bool:
        """Write what is left of a partly written sample; True once nothing is left."""
        if self._out:
            try:
                n = os.write(self.master, self._out)
            except BlockingIOError:
                return False
            del self._out[:n]
        return not self._out

    def unread(self) -> int:
        """Bytes sent that the reader has not taken yet."""
        buf = bytearray(4)
        fcntl.ioctl(self.slave, termios.TIOCINQ, buf)
        return int.from_bytes(buf, sys.byteorder) + len(self._out)

    def close(self) -> None:
        """Unplug: close both sides (a reader sees the device vanish) and remove the link if it is ours."""
        try:
            if os.readlink(self.link) == self.path:
                self.link.unlink()
        except OSError:
            pass
        os.close(self.slave)
        os.close(self.master)


class Uart:
    """Paces bytes at a UART's speed (8N1: 10 bits a byte); a full transmit buffer drops samples."""

    def __init__(self, bits_per_s: float, buffer: int = UART_BUFFER):
        self.bytes_per_s = bits_per_s / 10
        self.buffer = buffer
        self._queue = bytearray()
        self._credit = 0.0
        self._last = time.monotonic()

    def queue(self, data: bytes) -> bool:
        """Queue one sample's bytes; False when the buffer cannot take it."""
        if len(self._queue) + len(data) > self.buffer:
            return False
        self._queue += data
        return True

    def due(self) -> bytes:
        """The bytes whose transmission time has come."""
        now = time.monotonic()
        self._credit = min(self._credit + (now - self._last) * self.bytes_per_s, self.buffer)
        self._last = now
        n = min(int(self._credit), len(self._queue))
        self._credit -= n
        out = bytes(self._queue[:n])
        del self._queue[:n]
        return out

    def next_byte_s(self) -> float:
        """Seconds until the next queued byte may go (inf when idle)."""
        return math.inf if not self._queue else max(0.0, (1 - self._credit) / self.bytes_per_s)


# -- the device --------------------------------------------------------------------------------------
class VirtualDevice:
    """Sends samples on their schedule through the faults to the pty, unplugging and replugging on cue."""

    def __init__(self, samples, encoder: Encoder, link: Path, faults: Faults, uart: Uart | None = None,
                 disconnect_every_s: float | None = None, disconnect_for_s: float = 1.0,
                 restart_on_replug: bool = False, clock_start_us: int = 0, stall_every_s: float | None = None,
                 stall_for_s: float = 1.0, stall_extra: int = 0, clock: bool = True):
        self.samples = samples
        self.encoder = encoder
        self.link = link
        self.faults = faults
        self.uart = uart
        self.disconnect_every_s = disconnect_every_s
        self.disconnect_for_s = disconnect_for_s
        self.restart_on_replug = restart_on_replug
        self.clock_start_us = clock_start_us
        self.stall_every_s = stall_every_s
        self.stall_for_s = stall_for_s
        self.stall_extra = stall_extra
        self.clock = clock
        self.counts: Counter[str] = Counter()
        self.pty: Pty | None = None
        self._seq_base = 0  # seq and clock restart here when the device reboots on a replug
        self._t_base_s = 0.0
        self._next_t_s = 0.0  # roughly when the next sample falls, s of device time
        self._index = 0
        self._next_heartbeat_s = 0.0
        self._block: tuple[np.ndarray, list] = (np.zeros(0), [])  # simulated samples not sent yet ...
        self._k = 0  # ... from this one
        self._held: bytearray | None = None  # the output held back while it stalls

    def run(self, stop: threading.Event, duration_s: float | None = None, on_plug=None) -> None:
        """Send until stop is set or duration_s has passed; on_plug(path) is called after each plug-in."""
        rate = self.samples.rate_hz
        start = time.monotonic()
        end = math.inf if duration_s is None else start + duration_s
        self._plug(on_plug)
        next_unplug = start + self.disconnect_every_s if self.disconnect_every_s else math.inf
        replug_at = math.inf
        next_stall = start + self.stall_every_s if self.stall_every_s else math.inf
        release_at = math.inf
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                if now >= next_unplug:
                    self._unplug()
                    replug_at, next_unplug = now + self.disconnect_for_s, math.inf
                if now >= replug_at:
                    if self.restart_on_replug:
                        self._seq_base, self._t_base_s = self._index, self._next_t_s
                    self._plug(on_plug)
                    replug_at, next_unplug = math.inf, now + self.disconnect_every_s
                if now >= next_stall:
                    self._held = bytearray()
                    self.counts["stalls"] += 1
                    release_at, next_stall = now + self.stall_for_s, math.inf
                # Every sample whose time has come goes now; a late wake-up sends a burst, as USB does.
                due = int((now - start) * rate) + 1
                while self._index < due:
                    self._emit_next()
                if now >= release_at:
                    for _ in range(self.stall_extra):
                        self._emit_next()
                    start -= self.stall_extra / rate  # its sample clock runs that far ahead from now on
                    self._release()
                    release_at, next_stall = math.inf, now + self.stall_every_s
                self._pump()
                wake = start + self._index / rate
                if self.uart is not None:
                    wake = min(wake, time.monotonic() + self.uart.next_byte_s())
                stop.wait(max(0.0, min(wake, end, next_unplug, replug_at, next_stall, release_at) - time.monotonic()))
            self._release()
            self._drain()
        finally:
            if self.pty is not None:
                self.pty.close()
                self.pty = None

    def _emit_next(self) -> None:
        """Encode and send the next simulated sample."""
        if self._k == len(self._block[0]):
            self._block, self._k = self.samples.block(max(1, int(self.samples.rate_hz * BLOCK_S))), 0
        times, counts = self._block
        self._emit(float(times[self._k]), counts[self._k])
        self._k += 1

    def _emit(self, t_s: float, counts: tuple[int, ...]) -> None:
        seq = self._index - self._seq_base
        self._index += 1
        self._next_t_s = t_s + 1.0 / self.samples.rate_hz
        if self.pty is None:
            self.counts["unplugged"] += 1  # the device runs on, but nobody hears it
            return
        t_us = self.clock_start_us + int(round((t_s - self._t_base_s) * 1e6)) if self.clock else None
        heartbeat = getattr(self.encoder, "heartbeat", None)
        if heartbeat is None:
            data = self.encoder.encode(Frame(counts, t_us, seq))
        else:
            # MAVLink numbers every packet itself, heartbeats included.
            data = self.encoder.encode(Frame(counts, t_us, None))
            if t_s >= self._next_heartbeat_s:
                self._next_heartbeat_s = t_s + HEARTBEAT_S
                data = heartbeat() + data
        data = self.faults.apply(data)
        if data is None:
            return
        if self.uart is not None:
            self.counts["sent" if self.uart.queue(data) else "uart_overflow"] += 1
            return
        if self._held is not None:
            self._held += data
            self.counts["sent"] += 1
        elif self.pty.send(data):
            self.counts["sent"] += 1
        else:
            self.counts["overflow"] += 1

    def _release(self) -> None:
        """End a stall: what was held goes to the pty in one write (the rest as the reader takes it)."""
        held, self._held = self._held, None
        if not held:
            return
        if self.pty is None:
            self.counts["held_bytes_unplugged"] += len(held)  # unplugged while stalled: the buffer went too
            return
        self.pty.send_all(bytes(held))
        self.counts["held_bytes"] += len(held)

    def _pump(self) -> None:
        """Move bytes on: the UART's due bytes to the pty, or what is left of a partly written sample."""
        if self.pty is None:
            return
        if self.uart is None:
            self.pty.flush()
            return
        data = self.uart.due()
        if data and self._held is not None:
            self._held += data  # the UART's bytes are held on the way to the host
        elif data and not self.pty.send(data):
            self.counts["overflow_bytes"] += len(data)

    def _plug(self, on_plug) -> None:
        self.pty = Pty(self.link)
        self.counts["plugs"] += 1
        log.info("plugged in: %s -> %s", self.link, self.pty.path)
        if on_plug is not None:
            on_plug(str(self.link))

    def _unplug(self) -> None:
        log.info("unplugged %s", self.pty.path)
        self.pty.close()
        self.pty = None
        self.counts["disconnects"] += 1

    def _drain(self) -> None:
        """Give the reader a moment to take the bytes already sent, so a clean stop loses nothing."""
        deadline = time.monotonic() + DRAIN_S
        unread, moved = None, time.monotonic()
        while self.pty is not None and time.monotonic() < deadline:
            self._pump()
            now, left = time.monotonic(), self.pty.unread()
            if left == 0 and (self.uart is None or self.uart.next_byte_s() == math.inf):
                return
            if left != unread:
                unread, moved = left, now
            elif now - moved > DRAIN_STALL_S:
                return  # nobody is reading
            time.sleep(0.005)

    def stats(self) -> dict:
        """What was sent and injected, by kind."""
        out = dict(self.counts)
        out.update(self.faults.counts)
        out["samples"] = self._index
        return out


# -- command line ------------------------------------------------------------------------------------
def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"a probability lies in 0..1, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The imubus-vdev command line."""
    p = ArgumentParser(
        prog="imubus-vdev", formatter_class=HelpFormatter,
        description="A virtual serial IMU: opens a pseudo-terminal, points --link at it and writes the "
                    "simulated Acc_Gyro board's samples (or a recording's) in a wire format, with optional "
                    "faults and unplugs. Prints 'port: PATH' on stdout once the port exists; read it with "
                    "imubus-acquire --source serial --port PATH.")
    p.add_argument("--format", required=True, choices=["acc_gyro", "csv", "frame", "mavlink"],
                   help="wire format: acc_gyro lines AdcRx,..,AdcGyroYZ,t_us; csv lines of integers in the "
                        "order of --columns; frame: binary frames of 5 counts; mavlink: HIGHRES_IMU messages "
                        "with the simulator's specific force and body rates in SI units")
    p.add_argument("--columns", default=DEFAULT_COLUMNS, metavar="MAP",
                   help="with --format csv: the columns of each line, as imubus-acquire --columns names "
                        "them (the board has no Z gyro: gz is 0); the default is acquire's, so the two "
                        "work together without options")
    p.add_argument("--rate", type=_positive, default=200.0, metavar="HZ",
                   help="sample rate (with --from-csv: the recording's own timing is used)")
    p.add_argument("--link", default=DEFAULT_LINK, metavar="PATH",
                   help="symlink to the pty, re-pointed at the new pty after each replug")
    p.add_argument("--baud-limit", type=_positive, metavar="BPS",
                   help="pace the bytes as a UART at this many bits/s (8N1) would; samples that do not fit "
                        f"its {UART_BUFFER}-byte transmit buffer are dropped; without it bytes go as fast as the pty takes them")
    p.add_argument("--from-csv", metavar="RAW.csv",
                   help="replay a recording of ADC counts (columns t,AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ, "
                        "as imubus-acquire --record-csv writes) instead of simulating, repeated end to end")
    p.add_argument("--garbage", type=_probability, default=0.0, metavar="P",
                   help=f"probability of a burst of 1..{MAX_GARBAGE} random bytes before a sample")
    p.add_argument("--drop", type=_probability, default=0.0, metavar="P",
                   help="probability that a sample is silently not sent")
    p.add_argument("--corrupt", type=_probability, default=0.0, metavar="P",
                   help="probability of one flipped bit in a sample's bytes")
    p.add_argument("--disconnect-every", type=_positive, metavar="S",
                   help="unplug after every S seconds plugged in (the pty closes, the link goes)")
    p.add_argument("--disconnect-for", type=_positive, default=1.0, metavar="S",
                   help="how long each unplug lasts before a new pty appears behind the link")
    p.add_argument("--restart-on-replug", action="store_true",
                   help="the device reboots on each replug: its clock and sequence number start again "
                        "(from --clock-start-us and 0)")
    p.add_argument("--clock-start-us", type=_non_negative_int, default=0, metavar="US",
                   help="the device clock (micros()) at the first sample; near 4294967296 it tests the wrap")
    p.add_argument("--no-clock", action="store_true",
                   help="a device without a clock: lines carry no t_us (acc_gyro, csv); the reader has only "
                        "the arrivals to time them by")
    p.add_argument("--stall-every", type=_positive, metavar="S",
                   help="hold the output back after every S seconds of sending (the device samples on into "
                        "its buffer), then flush it in one write")
    p.add_argument("--stall-for", type=_positive, default=1.0, metavar="S", help="how long each stall lasts")
    p.add_argument("--stall-extra", type=_non_negative_int, default=0, metavar="N",
                   help="each flush also carries N samples more than the stall held, sent at once (a buffer "
                        "dumped: more samples than the elapsed time holds); the sample clock runs N periods "
                        "ahead from then on")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulation and of the faults")
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after S seconds; without it, run until SIGINT")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run imubus-vdev; return the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s vdev: %(message)s")
    link = Path(args.link)
    if link.exists() and not link.is_symlink():
        print(f"imubus-vdev: {link} exists and is not a symlink; choose another --link", file=sys.stderr)
        return 2
    if args.no_clock and args.format not in NO_CLOCK_FORMATS:
        print(f"imubus-vdev: --no-clock needs a format whose time is optional ({', '.join(NO_CLOCK_FORMATS)}), "
              f"not {args.format}", file=sys.stderr)
        return 2
    si = args.format == "mavlink"
    try:
        samples = RecordingSamples(args.from_csv, si) if args.from_csv else SimSamples(args.rate, args.seed, si)
    except csvio.CsvError as e:
        print(f"imubus-vdev: {e}", file=sys.stderr)
        return 2
    columns = None
    if args.format == "csv":  # without a clock, the same columns less the time
        columns = ",".join(c for c in args.columns.split(",") if not (args.no_clock and c.strip() == "t_us"))
    try:
        encoder = make_encoder(args.format, columns=columns)
    except ValueError as e:
        print(f"imubus-vdev: error: --columns: {e}", file=sys.stderr)
        return 2
    device = VirtualDevice(samples, encoder, link,
                           Faults(args.drop, args.garbage, args.corrupt, args.seed),
                           Uart(args.baud_limit) if args.baud_limit else None,
                           args.disconnect_every, args.disconnect_for, args.restart_on_replug,
                           args.clock_start_us, args.stall_every, args.stall_for, args.stall_extra,
                           not args.no_clock)
    stop = stopping.set_on_stop(threading.Event())
    announced = []

    def on_plug(path: str) -> None:
        if not announced:
            print(f"port: {path}", flush=True)
            announced.append(path)

    log.info("%s at %g Hz on %s%s", args.format, samples.rate_hz, link,
             f" (columns {columns})" if args.format == "csv" else "")
    try:
        device.run(stop, args.duration, on_plug)
    except OSError as e:
        print(f"imubus-vdev: {e}", file=sys.stderr)
        return 1
    log.info("stats %s", json.dumps(device.stats(), sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
