"""The serial source: a port that survives unplugs, a decoder and a timeline, giving RAW batches.

SerialLink owns the port (any pyserial URL or device path): it reads what has arrived, and on
an unplug or a read error it closes the port and reopens it with back-off. RawAssembler is
pure: bytes and their arrival time in, RAW records out. SerialSource joins the two and keeps
the figures the status report shows.
"""

import errno
import logging
import threading
import time
from collections import Counter

import numpy as np
import serial

from imubus_contract import messages

from .formats import make_decoder
from .formats.base import Decoder, Frame
from .timing import Timeline

READ_TIMEOUT_S = 0.05  # longest a read blocks, so a stop request is seen promptly
BACKOFF_S = (0.1, 2.0)  # first and longest wait between attempts to reopen the port
MAX_CHUNK = 1 << 16  # bytes taken in one read, at most
_REMIND_EVERY_S = 10.0  # a port that stays away is mentioned again this often
_SLOTS = messages.RAW["counts"].shape[0]
_I32 = (-(1 << 31), (1 << 31) - 1)
_NO_Z_GYRO_FORMATS = ("acc_gyro",)  # formats whose lines carry no z gyro whatever their length


class PortConfigError(ValueError):
    """A port name or setting that no retry can fix (e.g. an unknown URL scheme, a bad baud rate)."""


class SerialLink:
    """A serial port that is read in chunks and reopened after an unplug, with back-off.

    State: "waiting" until the port has opened once, then "connected" or "disconnected".
    Every successful open increments `connections`, so a reader can tell a reconnect happened.
    """

    def __init__(self, port: str, baud: int, read_timeout_s: float = READ_TIMEOUT_S,
                 backoff_s: tuple[float, float] = BACKOFF_S, log: logging.Logger | None = None):
        self.port = port
        self.baud = baud
        self.read_timeout_s = read_timeout_s
        self.backoff_s = backoff_s
        self.log = log or logging.getLogger("imubus.acquire")
        self._serial = None
        self.state = "waiting"
        self.connections = 0
        self.outages = 0
        self.down_since = time.monotonic()  # start of the current outage (or of the wait for the port)
        self.last_outage_s: float | None = None
        self.total_outage_s = 0.0
        self.last_error: str | None = None
        self._delay = backoff_s[0]
        self._next_try = 0.0
        self._reminded = self.down_since
        self._announced = False

    @property
    def outage_s(self) -> float:
        """How long the port has been away (0 while connected), s."""
        return 0.0 if self.state == "connected" else time.monotonic() - self.down_since

    def read(self, stop: threading.Event) -> bytes | None:
        """The bytes that arrived next (b'' after a quiet read timeout), or None while the port is away.

        Blocks at most the read timeout while connected, at most one back-off step while not.
        """
        if self._serial is None and not self._try_open(stop):
            return None
        data = b""
        try:
            data = self._serial.read(1)  # waits up to the read timeout for the first byte
            # A tty hands a backlog over 4 KB at a time: take all that is waiting, so the samples of
            # one flush reach the timeline as one read and are placed back from its arrival.
            while data and len(data) < MAX_CHUNK and (waiting := self._serial.in_waiting):
                data += self._serial.read(min(waiting, MAX_CHUNK - len(data)))
        except (serial.SerialException, OSError) as e:
            # pyserial on Linux: an unplugged device (or a closed pty) reads as "ready but no data"
            # (SerialException) or EIO; in_waiting raises a bare OSError.
            self._lost(e)
            # What was read before the device vanished is its last samples: they still count.
            return data or None
        return data

    def close(self) -> None:
        """Close the port, if open."""
        if self._serial is not None:
            try:
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
            self._serial = None

    def _try_open(self, stop: threading.Event) -> bool:
        wait = self._next_try - time.monotonic()
        if wait > 0 and stop.wait(wait):
            return False
        try:
            # exclusive: a second reader on the same port would steal half the bytes.
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=self.read_timeout_s,
                                                 exclusive=True)
        except ValueError as e:
            raise PortConfigError(f"cannot use serial port {self.port!r}: {e}") from None
        except (serial.SerialException, OSError) as e:
            self._failed_open(e)
            return False
        now = time.monotonic()
        self.connections += 1
        if self.state == "disconnected":
            self.last_outage_s = now - self.down_since
            self.total_outage_s += self.last_outage_s
            self.log.info("reconnected to %s after %.2f s", self.port, self.last_outage_s)
        else:
            self.log.info("opened %s at %d baud", self.port, self.baud)
        self.state = "connected"
        self._delay = self.backoff_s[0]
        return True

    def _failed_open(self, error: Exception) -> None:
        now = time.monotonic()
        self.last_error = str(error)
        if getattr(error, "errno", None) == errno.EACCES:
            self.last_error += " (on Linux the user needs to be in the port's group, often dialout)"
        if self.state == "waiting" and not self._announced:
            self._announced = True
            self.log.warning("cannot open %s yet (%s); retrying every %g-%g s until it appears",
                             self.port, self.last_error, *self.backoff_s)
        elif now - self._reminded >= _REMIND_EVERY_S:
            self._reminded = now
            self.log.warning("%s still unavailable after %.0f s (%s); still retrying",
                             self.port, now - self.down_since, self.last_error)
        self._next_try = now + self._delay
        self._delay = min(2 * self._delay, self.backoff_s[1])

    def _lost(self, error: Exception) -> None:
        self.close()
        now = time.monotonic()
        self.state = "disconnected"
        self.outages += 1
        self.down_since = self._reminded = now
        self.last_error = str(error)
        self.log.warning("lost %s (%s); reopening with back-off %g s doubling to %g s",
                         self.port, error, *self.backoff_s)
        self._delay = self.backoff_s[0]
        self._next_try = now + self._delay


def gyro_z_absent(format_name: str, frame: Frame, decoder: Decoder) -> bool:
    """True when this frame's format carries no z gyro (acc_gyro, 5-channel frames, csv without gz)."""
    if format_name in _NO_Z_GYRO_FORMATS or len(frame.counts) < _SLOTS:
        return True
    columns = getattr(decoder, "columns", None)
    return format_name == "csv" and columns is not None and "gz" not in columns


class RawAssembler:
    """Bytes with their arrival time (ns, host clock) -> RAW records, through a decoder and a Timeline.

    seq is the service's own count of published samples (+1 each); losses are flagged GAP, as
    the Timeline finds them. The Timeline is made once the decoder knows its format (auto
    decides on the first bytes), from that format's time wrap and sequence modulo.
    """

    def __init__(self, decoder: Decoder, nominal_rate_hz: float | None = None):
        self.decoder = decoder
        self.nominal_rate_hz = nominal_rate_hz
        self.timeline: Timeline | None = None
        self.errors: Counter[str] = Counter()  # the assembler's own drops
        self.samples = 0
        self.lost = 0  # samples the timeline found missing
        self.channels: int | None = None  # channels in the latest frame
        self._last_t_sensor_ns: int | None = None

    @property
    def format_name(self) -> str | None:
        """The format being decoded, once known."""
        chosen = getattr(self.decoder, "chosen", None)
        return chosen if self.decoder.name == "auto" else self.decoder.name

    def push(self, data: bytes, arrival_ns: int) -> np.ndarray:
        """The RAW records of every complete sample in data (possibly none)."""
        frames = self.decoder.feed(data)
        if not frames:
            return messages.empty(messages.Kind.RAW, 0)
        if self.timeline is None:
            self.timeline = Timeline(nominal_rate_hz=self.nominal_rate_hz, time_wrap_us=self.decoder.time_wrap_us,
                                     seq_modulo=self.decoder.seq_modulo)
        name = self.format_name
        times, counts, flags = [], [], []
        for i, frame in enumerate(frames):
            # How many follow it in this read: without device time, that says when it was due.
            stamp = self.timeline.push(frame.device_time_us, frame.seq, arrival_ns, len(frames) - 1 - i)
            if stamp is None:
                continue  # the timeline counts why
            values = frame.counts[:_SLOTS]
            if not values or min(values) < _I32[0] or max(values) > _I32[1]:
                self.errors["counts_out_of_range"] += 1
                continue
            t_sensor_ns = int(stamp.t_sensor_ns)
            if self._last_t_sensor_ns is not None and t_sensor_ns <= self._last_t_sensor_ns:
                # The Timeline promises increasing time; a filter downstream must never see dt <= 0.
                self.errors["time_not_increasing"] += 1
                continue
            self._last_t_sensor_ns = t_sensor_ns
            times.append((t_sensor_ns, int(stamp.t_host_ns)))
            counts.append(values + (0,) * (_SLOTS - len(values)))
            flags.append((messages.GAP if stamp.gap else 0)
                         | (messages.GYRO_Z_ABSENT if gyro_z_absent(name, frame, self.decoder) else 0))
            self.lost += int(stamp.lost)
            self.channels = len(frame.counts)
        out = messages.empty(messages.Kind.RAW, len(times))
        if times:
            out["seq"] = np.arange(self.samples, self.samples + len(times), dtype=np.uint64)
            out["t_sensor_ns"], out["t_host_ns"] = np.array(times, dtype=np.int64).T
            out["counts"] = counts
            out["flags"] = flags
            self.samples += len(times)
        return out

    def reset(self) -> None:
        """After a reconnect: drop partial input and start a new timeline segment."""
        self.decoder.reset()
        if self.timeline is not None:
            self.timeline.reset()

    def counters(self) -> dict[str, int]:
        """Every drop and error reason so far, prefixed by where it was found."""
        out = {f"decode_{k}": v for k, v in self.decoder.errors.items()}
        # Messages of other kinds on a MAVLink link are expected, not errors, but still counted.
        out.update({f"ignored_{k}": v for k, v in getattr(self.decoder, "ignored", {}).items()})
        if self.timeline is not None:
            out.update({f"timeline_{k}": v for k, v in self.timeline.errors.items()})
        out.update({f"assemble_{k}": v for k, v in self.errors.items()})
        out["samples_lost"] = self.lost
        return out


class SerialSource:
    """A serial port's samples as RAW batches, one per read, with its figures for the status report."""

    def __init__(self, link: SerialLink, assembler: RawAssembler):
        self.link = link
        self.assembler = assembler
        self.bytes_read = 0
        self._connections_seen = 0
        self._announced = False  # the format auto chose has been logged

    @classmethod
    def open(cls, port: str, baud: int, format_name: str, columns: str | None = None,
             nominal_rate_hz: float | None = None, log: logging.Logger | None = None) -> "SerialSource":
        """A source for the port (opened on the first read) decoding the named format."""
        options = {"columns": columns} if columns is not None else {}
        return cls(SerialLink(port, baud, log=log), RawAssembler(make_decoder(format_name, **options),
                                                                 nominal_rate_hz))

    def read(self, stop: threading.Event) -> np.ndarray | None:
        """The RAW batch of the next read (None while the port is away; possibly empty)."""
        data = self.link.read(stop)
        if data is None:
            return None
        arrival_ns = time.time_ns()
        if self.link.connections != self._connections_seen:
            if self._connections_seen:
                self.assembler.reset()  # the device may have restarted; no half frame carries over
            self._connections_seen = self.link.connections
        if not data:
            return None
        self.bytes_read += len(data)
        batch = self.assembler.push(data, arrival_ns)
        if not self._announced and self.assembler.format_name is not None:
            self._announced = True
            decoder = self.assembler.decoder
            if decoder.name == "auto":
                self.link.log.info("format auto chose %s: %s", decoder.chosen, decoder.reason)
        return batch

    def close(self) -> None:
        """Close the port."""
        self.link.close()

    def counters(self) -> dict[str, int]:
        """Running totals for the status report's counters."""
        out = self.assembler.counters()
        out.update(outages=self.link.outages, reconnects=max(self.link.connections - 1, 0),
                   bytes_read=self.bytes_read, samples_published=self.assembler.samples)
        return out

    def detail(self) -> dict:
        """The status report's detail: port, link state, format and clock figures."""
        link, asm = self.link, self.assembler
        decoder = asm.decoder
        d = {"source": "serial", "port": link.port, "baud": link.baud, "state": link.state,
             "outage_s": round(link.outage_s, 3), "last_outage_s": _rounded(link.last_outage_s, 3),
             "total_outage_s": round(link.total_outage_s, 3), "last_error": link.last_error,
             "format_requested": decoder.name, "format": asm.format_name, "channels": asm.channels,
             "samples_published": asm.samples, "frames_decoded": decoder.frames}
        if decoder.name == "auto":
            d["format_reason"] = getattr(decoder, "reason", None)
        message = getattr(decoder, "last_message", None)  # an auto decoder passes on its choice's
        if message is not None:
            d["mavlink_message"] = message
        tl = asm.timeline
        if tl is not None:
            # clock_offset_ms: the host time (ms since the epoch) of t_sensor_ns = 0.
            d.update(rate_hz=_rounded(tl.rate_hz, 3), clock_offset_ms=_rounded(tl.offset_ns, 3, 1e-6),
                     clock_drift_ppm=_rounded(tl.drift_ppm, 2))
        return d


def _rounded(value, digits: int, scale: float = 1.0):
    """value × scale rounded for a report, or None when there is no (finite) value yet."""
    if value is None:
        return None
    value = float(value) * scale
    return round(value, digits) if np.isfinite(value) else None
