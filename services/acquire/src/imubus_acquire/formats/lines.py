"""What the text formats share: splitting a byte stream into lines and sorting out the bad ones."""

from .base import Decoder, Frame

MAX_LINE = 128  # bytes before the newline (a trailing \r included); longer lines are dropped
U32 = 2**32
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
_TEXT = bytes(range(0x20, 0x7F)) + b"\t\r"  # printable ASCII; anything else in a line is garbage


class LineDecoder(Decoder):
    """A Decoder for one sample per ASCII line; subclasses say how one line becomes a Frame."""

    time_wrap_us = U32  # micros() on a microcontroller

    def __init__(self):
        super().__init__()
        self._partial = bytearray()  # the unterminated end of the input so far
        self._discarding = False  # inside an overlong line: drop everything up to the next newline
        self.frame_bytes = 0  # bytes (newline included) of the lines that gave a frame

    def parse(self, line: bytes) -> Frame | str:
        """One line without its line ending -> a Frame, or the error reason."""
        raise NotImplementedError

    def feed(self, data: bytes) -> list[Frame]:
        if not isinstance(data, bytes):
            data = bytes(data)
        last = data.rfind(b"\n")
        if last < 0:
            if not self._discarding:
                self._partial += data
                if len(self._partial) > MAX_LINE:
                    self._overlong()
            return []
        if self._discarding:
            first = data.find(b"\n")
            self._discarding = False
            lines = data[first + 1:last].split(b"\n") if first < last else []
        else:
            lines = (bytes(self._partial) + data[:last]).split(b"\n")
        out = self._lines(lines)
        self._partial[:] = data[last + 1:]
        if len(self._partial) > MAX_LINE:
            self._overlong()
        return out

    def reset(self) -> None:
        if self._partial.strip():
            self.errors["partial_line"] += 1
        self._partial.clear()
        self._discarding = False

    def _overlong(self) -> None:
        self.errors["overlong_line"] += 1
        self._partial.clear()
        self._discarding = True

    def _lines(self, lines: list[bytes]) -> list[Frame]:
        out = []
        parse = self.parse
        errors = self.errors
        good_bytes = 0
        for line in lines:
            size = len(line)
            if size > MAX_LINE:
                errors["overlong_line"] += 1
                continue
            if line.endswith(b"\r"):
                line = line[:-1]
            if not line:
                continue
            result = parse(line)
            if result.__class__ is Frame:
                out.append(result)
                good_bytes += size + 1
                continue
            junk = line.translate(None, _TEXT)
            if junk:
                # Binary bytes: the line was cut by noise; skip from there to the next newline.
                start = line.index(junk[0])
                if line[:start].strip():
                    errors["partial_line"] += 1
                errors["garbage_bytes"] += len(line) - start
            elif line.strip():
                errors[result] += 1
        self.frames += len(out)
        self.frame_bytes += good_bytes
        return out


def int_fields(line: bytes, fields: list[bytes]) -> list[int] | None:
    """The line's fields as plain decimal integers (sign and surrounding spaces allowed), or None."""
    # int() also accepts digit-group underscores ("1_000"), which no device prints.
    if b"_" in line:
        return None
    try:
        return list(map(int, fields))
    except ValueError:
        return None
