"""The `mavlink` format: IMU messages from a MAVLink 1 or 2 stream, parsed and built with pymavlink.

Counts are fixed units whatever the message: counts[0..2] acceleration in 1e-4 m/s², counts[3..5]
angular rate in µrad/s, except RAW_IMU, whose raw values pass through in the board's own scale.
"""

import math
import re
from collections import Counter

from imubus_contract.units import STANDARD_GRAVITY
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .base import Decoder, Encoder, Frame

IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
ACC_PER_MG = STANDARD_GRAVITY * 10  # counts (1e-4 m/s²) per milli-g
GYRO_PER_MRAD = 1000  # counts (µrad/s) per mrad/s
ACC_PER_MS2 = 1e4
GYRO_PER_RADS = 1e6
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
_SCALED_TIME_WRAP_US = 2**32 * 1000  # time_boot_ms is a u32 of milliseconds

_MARKER = re.compile(b"[\xfd\xfe]")  # MAVLink 2 and MAVLink 1 start bytes
_V1, _V2 = 0xFE, 0xFD
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_MAX_PAYLOAD = {msg_id: cls.unpacker.size for msg_id, cls in mavlink.mavlink_map.items()}  # bytes, extensions included


class MavlinkDecoder(Decoder):
    """IMU samples from MAVLink packets; other messages are counted in `ignored`, not as errors.

    A stream can carry several IMU messages (RAW_IMU beside SCALED_IMU2, several sources): the
    decoder follows one, `message` if given, else the first IMU message it sees, from the same
    system, component and IMU id; the rest are ignored too. seq is None: MAVLink's packet
    sequence counts every message, so it says nothing about lost IMU samples.
    """

    name = "mavlink"

    def __init__(self, message: str | None = None):
        super().__init__()
        if message is not None and message not in IMU_MESSAGES:
            raise ValueError(f"unknown IMU message {message!r}: use one of {', '.join(IMU_MESSAGES)}")
        self.message = message
        self.last_message: str | None = None  # type of the IMU message decoded last
        self.ignored: Counter[str] = Counter()  # message type -> count of valid packets not used
        self.packets = 0  # valid MAVLink packets of any type
        self.frame_bytes = 0  # bytes of valid packets (used or ignored)
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self._source = None  # (system, component, message type, IMU id) being followed

    @property
    def time_wrap_us(self) -> int | None:
        """SCALED_IMU's time_boot_ms wraps after 2**32 ms; the 64-bit time_usec never does."""
        if self.last_message is not None and self.last_message.startswith("SCALED_IMU"):
            return _SCALED_TIME_WRAP_US
        return None

    @property
    def ignored_message(self) -> int:
        """Valid packets that were not the followed IMU message."""
        return sum(self.ignored.values())

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        errors = self.errors
        n = len(buf)
        pos = 0
        while True:
            match = _MARKER.search(buf, pos)
            if match is None:
                if n > pos:
                    errors["garbage_bytes"] += n - pos
                pos = n
                break
            i = match.start()
            if i > pos:
                errors["garbage_bytes"] += i - pos
                pos = i
            # Check the header before waiting for the length it claims, so a false start byte in
            # noise rarely holds up the packets behind it.
            if buf[i] == _V1:
                if n - i < 6:
                    break
                size, msg_id = buf[i + 1], buf[i + 5]
                end = i + 6 + size + 2
            else:
                if n - i < 10:
                    break
                size, flags = buf[i + 1], buf[i + 2]
                msg_id = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                if flags & ~_SIGNED:
                    self._bad()
                    pos = i + 1
                    continue
                end = i + 10 + size + 2 + (_SIGNATURE_LEN if flags & _SIGNED else 0)
            if size > _MAX_PAYLOAD.get(msg_id, -1):
                self._bad()  # an unknown id (its CRC cannot be checked) or a payload too long for it
                pos = i + 1
                continue
            if end > n:
                break
            try:
                msg = self._mav.decode(buf[i:end])
            except Exception:  # pymavlink raises MAVError, and struct or value errors on odd input
                msg = None
            if msg is None:
                self._bad()
                pos = i + 1
                continue
            self.packets += 1
            self.frame_bytes += end - i
            pos = end
            frame = self._imu(msg)
            if frame is not None:
                out.append(frame)
        if pos:
            del buf[:pos]
        self.frames += len(out)
        return out

    def reset(self) -> None:
        if self._buf:
            self.errors["garbage_bytes"] += len(self._buf)
        self._buf.clear()

    def _bad(self) -> None:
        self.errors["mavlink_bad"] += 1
        self.errors["garbage_bytes"] += 1

    def _imu(self, msg) -> Frame | None:
        """The Frame of an IMU message from the followed source, else None (counted as ignored)."""
        kind = msg.get_type()
        if kind not in IMU_MESSAGES or (self.message is not None and kind != self.message):
            self.ignored[kind] += 1
            return None
        # HIGHRES_IMU and RAW_IMU number their IMUs in a field `id` (not the class's message id).
        imu_id = msg.id if "id" in msg.fieldnames else 0
        source = (msg.get_srcSystem(), msg.get_srcComponent(), kind, imu_id)
        if self._source is None:
            self._source = source
        elif source != self._source:
            self.ignored[kind] += 1
            return None
        if kind == "HIGHRES_IMU":
            values = (msg.xacc * ACC_PER_MS2, msg.yacc * ACC_PER_MS2, msg.zacc * ACC_PER_MS2,
                      msg.xgyro * GYRO_PER_RADS, msg.ygyro * GYRO_PER_RADS, msg.zgyro * GYRO_PER_RADS)
            if not all(math.isfinite(v) and INT32_MIN <= v <= INT32_MAX for v in values):
                self.errors["out_of_range"] += 1
                return None
            counts = tuple(round(v) for v in values)
            t_us = msg.time_usec
        elif kind == "RAW_IMU":
            counts = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
            t_us = msg.time_usec
        else:
            counts = (round(msg.xacc * ACC_PER_MG), round(msg.yacc * ACC_PER_MG), round(msg.zacc * ACC_PER_MG),
                      msg.xgyro * GYRO_PER_MRAD, msg.ygyro * GYRO_PER_MRAD, msg.zgyro * GYRO_PER_MRAD)
            t_us = msg.time_boot_ms * 1000
        self.last_message = kind
        return Frame(counts, t_us, None)


class MavlinkEncoder(Encoder):
    """Builds one IMU message per Frame (counts in the decoder's units) with pymavlink."""

    name = "mavlink"

    def __init__(self, message: str = "HIGHRES_IMU", version: int = 2, src_system: int = 1, src_component: int = 1):
        if message not in IMU_MESSAGES:
            raise ValueError(f"unknown IMU message {message!r}: use one of {', '.join(IMU_MESSAGES)}")
        if version not in (1, 2):
            raise ValueError("MAVLink version must be 1 or 2")
        self.message = message
        self.version = version
        self._mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)

    def encode(self, frame: Frame) -> bytes:
        """One packet; a Frame's seq sets the packet sequence (mod 256), else it counts up by itself."""
        if len(frame.counts) != 6:
            raise ValueError(f"mavlink carries 6 counts (acc 1e-4 m/s², rate µrad/s), got {len(frame.counts)}")
        ax, ay, az, gx, gy, gz = frame.counts
        t_us = frame.device_time_us or 0
        mav = self._mav
        if self.message == "HIGHRES_IMU":
            msg = mav.highres_imu_encode(t_us, ax / ACC_PER_MS2, ay / ACC_PER_MS2, az / ACC_PER_MS2,
                                         gx / GYRO_PER_RADS, gy / GYRO_PER_RADS, gz / GYRO_PER_RADS,
                                         0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111)
        elif self.message == "RAW_IMU":
            msg = mav.raw_imu_encode(t_us, ax, ay, az, gx, gy, gz, 0, 0, 0)
        else:
            encode = getattr(mav, self.message.lower() + "_encode")
            msg = encode((t_us // 1000) % 2**32,
                         *(_int16(c / ACC_PER_MG) for c in (ax, ay, az)),
                         *(_int16(c / GYRO_PER_MRAD) for c in (gx, gy, gz)), 0, 0, 0)
        return self._pack(msg, frame.seq)

    def heartbeat(self) -> bytes:
        """A HEARTBEAT packet (a generic vehicle, autopilot none), as a device interleaves them."""
        return self._pack(self._mav.heartbeat_encode(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def _pack(self, msg, seq: int | None = None) -> bytes:
        mav = self._mav
        if seq is not None:
            mav.seq = seq % 256
        data = msg.pack(mav, force_mavlink1=self.version == 1)
        mav.seq = (mav.seq + 1) % 256
        return data


def _int16(value: float) -> int:
    """Rounded and clamped to int16, as a device saturates."""
    return max(-32768, min(32767, round(value)))

