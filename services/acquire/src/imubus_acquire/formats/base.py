"""What every wire-format decoder shares: the decoded sample, the counters, the interface."""

from collections import Counter
from dataclasses import dataclass


@dataclass(frozen=True)
class Frame:
    """One decoded sample as the device sent it."""

    counts: tuple[int, ...]  # channel values as integers, in the format's channel order
    device_time_us: int | None = None  # device clock, µs, as sent (may wrap: see Decoder.time_wrap_us)
    seq: int | None = None  # device sequence number, as sent (wraps at Decoder.seq_modulo)


class Decoder:
    """A pure byte-stream decoder: feed() it bytes in any chunking, get the complete frames back.

    It never raises on bad input: every byte it cannot use is counted in `errors` by reason, and
    it resynchronises within one frame or line. reset() forgets any partial input (after a
    reconnect, so no half line is glued to the next).
    """

    name = ""
    time_wrap_us: int | None = None  # device time wraps modulo this many µs (None: never, or no time)
    seq_modulo: int | None = None  # sequence numbers wrap modulo this (None: the format has none)

    def __init__(self):
        self.errors: Counter[str] = Counter()
        self.frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        """Decode as many complete frames as the bytes so far allow."""
        raise NotImplementedError

    def reset(self) -> None:
        """Drop any partial frame or line held from earlier input."""
        raise NotImplementedError


class Encoder:
    """The inverse of a Decoder, for the virtual device and the tests."""

    name = ""

    def encode(self, frame: Frame) -> bytes:
        """The bytes a device sends for one frame."""
        raise NotImplementedError
