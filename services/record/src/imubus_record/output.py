"""Where a recording goes: one file, or the parts of a split one, named as rosbag2 names them.

Without --max-duration or --max-size the recording is OUT.mcap itself. With either, it is
OUT_0.mcap, OUT_1.mcap, ...: a new part begins when the current one spans the duration (by log
time) or has reached the size on disk. Every part is a complete MCAP file of its own, and each
begins with the calibration in force, repeated, so that any part can be read alone.
"""

import os
from pathlib import Path

from imubus_contract.recording import COMPRESSIONS, FLUSH_S, RecordingWriter

SUFFIX = ".mcap"


def part_path(path: Path, index: int) -> Path:
    """The index-th part of a split recording: OUT.mcap -> OUT_<index>.mcap."""
    return path.with_name(f"{path.stem}_{index}{path.suffix}")


def check_path(path: Path, split: bool) -> None:
    """ValueError unless a new recording can be made at path (never over an earlier one)."""
    if path.suffix != SUFFIX:
        raise ValueError(f"{path}: a recording's name ends in {SUFFIX}")
    folder = path.parent
    if not folder.is_dir():
        raise ValueError(f"{path}: there is no directory {folder}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: cannot write in {folder}")
    taken = sorted(folder.glob(f"{path.stem}_[0-9]*{SUFFIX}")) if split else ([path] if path.exists() else [])
    if taken:
        raise ValueError(f"{taken[0]} exists: choose another name, or move the earlier recording away")


class Output:
    """The writer of the current file; rotates to the next part of a split recording when it is due.

    One thread uses it (the recorder's writer thread), like the RecordingWriter it wraps.
    """

    def __init__(self, path, compression: str = "zstd", max_duration_s: float | None = None,
                 max_size: int | None = None, flush_s: float = FLUSH_S):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: choose from {', '.join(COMPRESSIONS)}")
        self.path = Path(path)
        self.compression = compression
        self.max_duration_ns = None if max_duration_s is None else int(max_duration_s * 1e9)
        self.max_size = max_size
        self.split = max_duration_s is not None or max_size is not None
        self.flush_s = flush_s
        self.repeat: dict[str, bytes] = {}  # JSON payloads by key that begin every part: the calibration in force
        self.closed: list[tuple[Path, int, int]] = []  # (path, bytes, messages) of the finished parts
        self.writer = self._open(None)

    def _open(self, previous: RecordingWriter | None) -> RecordingWriter:
        path = part_path(self.path, len(self.closed)) if self.split else self.path
        return RecordingWriter(path, compression=self.compression, flush_s=self.flush_s, follows=previous)

    @property
    def paths(self) -> list[Path]:
        """Every file of the recording so far, the current one last."""
        return [p for p, _, _ in self.closed] + [Path(self.writer.path)]

    @property
    def bytes(self) -> int:
        """Bytes on disk in all the files so far."""
        return sum(b for _, b, _ in self.closed) + self.writer.bytes_written

    @property
    def messages(self) -> int:
        """Messages in all the files so far (ROS 2 mirrors included)."""
        return sum(m for _, _, m in self.closed) + self.writer.messages

    def _due(self, log_time_ns: int) -> bool:
        w = self.writer
        if not self.split or w.messages <= len(self.repeat):
            return False  # a part holds at least one message beyond what it repeats
        if self.max_duration_ns is not None and log_time_ns - w.first_log_ns >= self.max_duration_ns:
            return True
        return self.max_size is not None and w.bytes_written >= self.max_size

    def writer_for(self, log_time_ns: int) -> RecordingWriter:
        """The writer a message logged at log_time_ns goes to: the next part's, if this one is full."""
        if self._due(log_time_ns):
            old = self.writer
            old.close()
            self.closed.append((Path(old.path), os.path.getsize(old.path), old.messages))
            self.writer = self._open(old)
            for key, payload in self.repeat.items():
                self.writer.add(key, payload, log_time_ns, is_json=True)
        return self.writer

    def close(self) -> None:
        """Finish the current file (its summary written)."""
        self.writer.close()
