"""The `frame` format: imubus's binary sample frame with a CRC-16 (layout in docs/serial-protocol.md)."""

import struct
from binascii import crc_hqx

from .base import Decoder, Encoder, Frame

SYNC = b"\xa5\x5a"
VERSION = 1
MAX_CHANNELS = 8
HEADER = struct.Struct("<BBHIB")  # L, version, seq, device time (µs), N: bytes 2..10
CRC = struct.Struct("<H")
_COUNTS = {n: struct.Struct(f"<{n}h") for n in range(1, MAX_CHANNELS + 1)}
_MIN_L, _MAX_L = 8 + 2, 8 + 2 * MAX_CHANNELS


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0 (check: 0x29B1)."""
    return crc_hqx(data, 0xFFFF)


def frame_size(channels: int) -> int:
    """Bytes on the wire for a frame of this many channels (13 + 2N)."""
    return 13 + 2 * channels


class FrameDecoder(Decoder):
    """Finds sync-delimited, CRC-checked frames anywhere in the byte stream."""

    name = "frame"
    time_wrap_us = 2**32
    seq_modulo = 2**16

    def __init__(self):
        super().__init__()
        self._buf = bytearray()
        self.frame_bytes = 0  # bytes that were part of a valid frame

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        errors = self.errors
        n = len(buf)
        pos = 0  # everything before pos is either decoded or counted as garbage
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # Keep a trailing first sync byte: its partner may come in the next chunk.
                keep = 1 if n > pos and buf[n - 1] == SYNC[0] else 0
                if n - keep > pos:
                    errors["garbage_bytes"] += n - keep - pos
                pos = n - keep
                break
            if i > pos:
                errors["garbage_bytes"] += i - pos
                pos = i
            if n - i < 4:
                break  # L and version not here yet
            length = buf[i + 2]
            # On any failure skip only this sync's first byte: a real frame may start inside.
            if length < _MIN_L or length > _MAX_L or length & 1:
                errors["bad_length"] += 1
                errors["garbage_bytes"] += 1
                pos = i + 1
                continue
            if buf[i + 3] != VERSION:
                errors["bad_version"] += 1
                errors["garbage_bytes"] += 1
                pos = i + 1
                continue
            end = i + 5 + length
            if end > n:
                break  # wait for the rest of the frame
            _, _, seq, t_us, channels = HEADER.unpack_from(buf, i + 2)
            if length != 8 + 2 * channels:
                errors["bad_length"] += 1
                errors["garbage_bytes"] += 1
                pos = i + 1
                continue
            if crc_hqx(buf[i + 2:end - 2], 0xFFFF) != CRC.unpack_from(buf, end - 2)[0]:
                errors["crc"] += 1
                errors["garbage_bytes"] += 1
                pos = i + 1
                continue
            out.append(Frame(_COUNTS[channels].unpack_from(buf, i + 11), t_us, seq))
            self.frame_bytes += end - i
            pos = end
        if pos:
            del buf[:pos]
        self.frames += len(out)
        return out

    def reset(self) -> None:
        if self._buf:
            self.errors["garbage_bytes"] += len(self._buf)
        self._buf.clear()


class FrameEncoder(Encoder):
    """Builds frames; numbers them itself when a Frame has no seq."""

    name = "frame"

    def __init__(self):
        self._next_seq = 0

    def encode(self, frame: Frame) -> bytes:
        """The frame's bytes; raises ValueError for 0 or more than 8 channels, a count outside int16 or no time."""
        channels = len(frame.counts)
        if not 1 <= channels <= MAX_CHANNELS:
            raise ValueError(f"a frame carries 1..{MAX_CHANNELS} channels, got {channels}")
        if frame.device_time_us is None:
            raise ValueError("the frame format always carries device time")
        seq = self._next_seq if frame.seq is None else frame.seq
        self._next_seq = (seq + 1) % 2**16
        try:
            body = HEADER.pack(8 + 2 * channels, VERSION, seq % 2**16, frame.device_time_us % 2**32, channels) \
                + _COUNTS[channels].pack(*frame.counts)
        except struct.error as e:
            raise ValueError(f"counts must be int16: {e}") from None
        return SYNC + body + CRC.pack(crc_hqx(body, 0xFFFF))
