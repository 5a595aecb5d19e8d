"""The recorder's writer thread: every payload from the bus into the output, as it came.

Each payload is stored byte for byte on the channel of its key: JSON (status reports, the
calibration replies) as JSON, imubus binary payloads under their kind's schema (with their ROS 2
mirrors), anything else under the Zenoh encoding it came with. The calibration in force is asked
of its queryable whenever calibrated samples carry a calibration_id no reply has described yet.
"""

import errno
import json
import time
from collections import Counter
from typing import Callable

from imubus_contract import codec, keys

from .output import Output

JSON_ENCODING = "application/json"
ASK_AGAIN_S = 5.0  # an id whose query got no reply is asked about again after this long
_DATA_KINDS = ("raw", "calibrated", "attitude", "truth")  # keys whose payloads the contract says are binary


class Recorder:
    """Writes what the subscribers queued; one thread calls it. svc is the running Service."""

    def __init__(self, output: Output, svc, ask_calibration: Callable[[], None]):
        self.output = output
        self.svc = svc
        self.ask_calibration = ask_calibration
        self.calibration_key = keys.calibration(svc.device)
        self.calibrated_key = keys.calibrated(svc.device)
        self.raw_key = keys.raw(svc.device)
        self._synced = {"payloads_recorded": 0, "samples_recorded": 0}  # what the service's counters have
        self.by_key: Counter[str] = Counter()  # payloads per key
        self.samples_by_key: Counter[str] = Counter()  # records in the imubus payloads per key
        self.described: set[int] = set()  # calibration ids (bus_id) a recorded reply describes
        self._asked: dict[int, float] = {}  # calibration id -> when it was last asked about (monotonic s)
        self._warned: set[str] = set()
        self.failure: OSError | None = None  # the write error that ended the recording

    # -- one payload --------------------------------------------------------------------------------
    def handle(self, key: str, payload: bytes, arrival_ns: int, encoding) -> None:
        """Store one payload that arrived at arrival_ns (ns since the Unix epoch)."""
        if self.failure is not None:
            self.svc.count("dropped_write_failed")  # nowhere to write it any more
            return
        try:
            self._store(key, payload, arrival_ns, str(encoding))
        except OSError as e:
            self._fail(e)

    def _store(self, key: str, payload: bytes, arrival_ns: int, encoding: str) -> None:
        writer = self.output.writer_for(arrival_ns)
        records = None
        if encoding.startswith(JSON_ENCODING) or key == self.calibration_key:
            writer.add(key, payload, arrival_ns, is_json=True)
            if key == self.calibration_key:
                self._calibration_reply(payload)
        elif payload[:4] == codec.MAGIC:
            try:
                records = writer.add(key, payload, arrival_ns)
            except codec.CodecError as e:
                writer.add_other(key, payload, arrival_ns, encoding)
                self._undecodable(key, str(e))
        else:
            writer.add_other(key, payload, arrival_ns, encoding)
            if _is_data_key(key):
                self._undecodable(key, f"not an imubus payload (encoding {encoding})")
        self.by_key[key] += 1  # the service's counters follow at sync_counters(): no lock per payload
        if records is not None and len(records):
            self.samples_by_key[key] += len(records)
            if key == self.raw_key:  # the latency of the source stream stands for all
                self.svc.observe_latency(records["t_host_ns"][-1:])
            if key == self.calibrated_key:
                for bus_id in {int(records["calibration_id"][0]), int(records["calibration_id"][-1])}:
                    self._maybe_ask(bus_id)

    def _undecodable(self, key: str, why: str) -> None:
        self.svc.count("stored_undecodable")
        if key not in self._warned:  # once per key: the count says how often
            self._warned.add(key)
            self.svc.log.warning("%s: %s; stored as it came (counted as stored_undecodable)", key, why)

    # -- calibrations -------------------------------------------------------------------------------
    def _calibration_reply(self, payload: bytes) -> None:
        self.svc.count("calibration_replies")
        self.output.repeat[self.calibration_key] = payload  # each later part of a split recording begins with it
        try:
            self.described.add(int(json.loads(payload)["bus_id"]))
        except (ValueError, KeyError, TypeError) as e:
            self.svc.log.warning("calibration reply without a usable bus_id (%s: %s); stored as it came",
                                 type(e).__name__, e)

    def _maybe_ask(self, bus_id: int) -> None:
        now = time.monotonic()
        if bus_id in self.described or now - self._asked.get(bus_id, -ASK_AGAIN_S) < ASK_AGAIN_S:
            return
        self._asked[bus_id] = now
        self.svc.count("calibration_queries")
        self.ask_calibration()

    # -- ending -------------------------------------------------------------------------------------
    def idle(self) -> None:
        """Nothing arrived for a while: hand the chunk in progress to the OS once it is due."""
        if self.failure is None:
            try:
                self.output.writer.flush_if_due()
            except OSError as e:
                self._fail(e)

    def _fail(self, e: OSError) -> None:
        """A write failed: say so in one line, keep what can be kept, and stop the service."""
        self.failure = e
        self.svc.count("write_failures")
        path = getattr(e, "filename", None) or self.output.writer.path
        why = "the disk is full" if e.errno in (errno.ENOSPC, errno.EDQUOT) else "the write failed"
        self.svc.log.error("cannot write %s: %s (%s); recording stopped, the file is readable up to its last "
                           "complete chunk (imubus info %s)", path, e.strerror or e, why, path)
        try:
            self.output.close()
        except (OSError, ValueError):
            pass  # the same error again (or the file was already closed): it stays without its summary
        self.svc.stop()

    def close(self) -> None:
        """Finish the recording (summary written); a failure to is logged as _fail does."""
        if self.failure is None:
            try:
                self.output.close()
            except OSError as e:
                self._fail(e)

    def sync_counters(self) -> None:
        """Bring the service's payloads_recorded and samples_recorded up to date."""
        for name, total in (("payloads_recorded", self.by_key.total()),
                            ("samples_recorded", self.samples_by_key.total())):
            if total > self._synced[name]:
                self.svc.count(name, total - self._synced[name])
                self._synced[name] = total

    def detail(self) -> dict:
        """The status detail: files, bytes, messages, channels and the payloads and samples per key."""
        out = self.output
        return {"file": str(out.writer.path), "files": [str(p) for p in out.paths], "bytes": out.bytes,
                "messages": out.messages, "channels": out.writer.channels, "compression": out.compression,
                "keys": dict(self.by_key), "samples": dict(self.samples_by_key),
                "calibrations": sorted(f"{i:08x}" for i in self.described)}


def _is_data_key(key: str) -> bool:
    try:
        return keys.parse(key)[1] in _DATA_KINDS
    except ValueError:
        return False
