"""The `acc_gyro` format: the Acc_Gyro board's five 10-bit ADC readings as an Arduino prints them."""

from .base import Encoder, Frame
from .lines import U32, LineDecoder, int_fields

ADC_MAX = 1023  # 10-bit ADC
CHANNELS = ("AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ")


class AccGyroDecoder(LineDecoder):
    """Lines `AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ[,t_us]`: counts 0..1023, t_us = micros() (u32)."""

    name = "acc_gyro"

    def parse(self, line: bytes) -> Frame | str:
        fields = line.split(b",")
        n = len(fields)
        if n != 5 and n != 6:
            return "field_count"
        values = int_fields(line, fields)
        if values is None:
            return "non_numeric"
        counts = tuple(values[:5])
        if min(counts) < 0 or max(counts) > ADC_MAX:
            return "out_of_range"
        if n == 5:
            return Frame(counts)
        t_us = values[5]
        if not 0 <= t_us < U32:
            return "out_of_range"
        return Frame(counts, t_us)


class AccGyroEncoder(Encoder):
    """Prints a Frame of five counts as the board's line, with t_us when the Frame has a time."""

    name = "acc_gyro"

    def __init__(self, newline: bytes = b"\r\n"):
        self.newline = newline  # Arduino's println() ends lines with \r\n

    def encode(self, frame: Frame) -> bytes:
        """One line; raises ValueError unless there are exactly five counts."""
        if len(frame.counts) != len(CHANNELS):
            raise ValueError(f"acc_gyro carries {len(CHANNELS)} counts, got {len(frame.counts)}")
        values = [int(c) for c in frame.counts]
        if frame.device_time_us is not None:
            values.append(frame.device_time_us % U32)
        return ",".join(map(str, values)).encode("ascii") + self.newline
