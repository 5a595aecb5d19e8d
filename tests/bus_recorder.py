"""A test's own recorder: every data payload of one device into an MCAP file with RecordingWriter, as the
recorder service writes them, plus the decoded batches per key for the test to look at."""

import threading
import time

import numpy as np

from imubus_contract import codec, keys, recording


class BusRecorder:
    """Subscribes to imu/<device>/** on a session; data payloads go to the file as they arrive."""

    def __init__(self, session, device: str, path):
        self.path = str(path)
        self.writer = recording.RecordingWriter(path, flush_s=60.0)
        self.batches: dict[str, list[np.ndarray]] = {}
        self.arrivals: dict[str, list[float]] = {}  # monotonic arrival time of each payload, per key
        self.status: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._sub = session.declare_subscriber(f"{keys.ROOT}/{device}/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        _, kind, _ = keys.parse(key)
        if kind not in ("raw", "calibrated", "attitude", "truth"):
            return
        payload = sample.payload.to_bytes()
        now = time.monotonic()
        with self._lock:
            if self._closed:
                return
            self.writer.add(key, payload, time.time_ns())
            self.batches.setdefault(key, []).append(codec.decode(payload)[1])
            self.arrivals.setdefault(key, []).append(now)

    def records(self, key: str) -> np.ndarray:
        """Every record received on key, in arrival order."""
        with self._lock:
            parts = list(self.batches.get(key, []))
        return np.concatenate(parts) if parts else np.zeros(0)

    def count(self, key: str) -> int:
        with self._lock:
            return sum(len(b) for b in self.batches.get(key, []))

    def close(self) -> str:
        """Stop recording and finish the file; its path."""
        self._sub.undeclare()
        with self._lock:
            self._closed = True
            self.writer.close()
        return self.path


def recorded(path, key: str) -> np.ndarray:
    """Every record of one key in a recording file, in file order."""
    parts = [recording.decode(e)[1] for e in recording.read(path) if e.topic == key
             and e.encoding == recording.IMUBUS_ENCODING]
    return np.concatenate(parts) if parts else np.zeros(0)
