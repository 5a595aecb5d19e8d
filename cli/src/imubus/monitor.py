"""What `imubus up` watches: which services are alive, their signed status, and now and then a sample.

The progress line must cost almost nothing at kHz rates, so the data streams are followed only
for a moment before each line (watch()), into Zenoh's own ring buffers with no Python per sample;
line() decodes the last payloads, matching an attitude with the truth of the same seq, and stops
following once it has shown one (a new subscription may take a while to reach the publisher on a
loaded machine: until then the monitor keeps it). Liveliness tells at once when a service is gone;
only status reports signed with up's per-run key are trusted.
"""

import json
import threading

import numpy as np
import zenoh
from imubus_contract import codec, keys
from imubus_contract.frames import roll_pitch_from_up
from imubus_contract.service import signed_by

RING_PAYLOADS = 64  # payloads each data subscription keeps, newest last
WATCH_S = 0.5  # how long before a line the data streams are followed


class Monitor:
    """Liveliness and status of a device's services, and the samples the progress line shows."""

    def __init__(self, sess: zenoh.Session, device: str, algorithm: str | None, status_key: bytes):
        self.session = sess
        self.device = device
        self.algorithm = algorithm  # None: the first attitude stream seen
        self.status_key = status_key
        self.forged = 0  # status reports not signed by up's own children: ignored
        self.alive: set[str] = set()
        self.status: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._subs = [
            sess.liveliness().declare_subscriber(keys.alive(device, "*"), self._on_alive, history=True),
            sess.declare_subscriber(keys.status(device, "*"), self._on_status),
        ]
        self._data = None  # (attitude, truth) ring-buffered subscribers while watching

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(service)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            report = json.loads(codec.payload_of(sample))
            if not signed_by(report, self.status_key):
                self.forged += 1  # not from a child of this up: another process may publish anything
                return
            with self._lock:
                self.status[report["service"]] = report
        except (ValueError, KeyError, TypeError, AttributeError):
            pass

    def is_alive(self, service: str) -> bool:
        """Whether the service's liveliness token is there now."""
        with self._lock:
            return service in self.alive

    def watch(self) -> None:
        """Start following the attitude and truth (until a line() shows an attitude)."""
        if self._data is None:
            ring = zenoh.handlers.RingChannel
            self._data = (self.session.declare_subscriber(keys.attitude(self.device, self.algorithm or keys.ANY),
                                                          ring(RING_PAYLOADS)),
                          self.session.declare_subscriber(keys.truth(self.device), ring(RING_PAYLOADS)))

    def sample(self) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        """(algorithm, latest attitude record, truth record of the same seq or None) since watch()."""
        if self._data is None:
            return self.algorithm or "attitude", None, None
        attitude_sub, truth_sub = self._data
        attitudes, truths = self._drain(attitude_sub), self._drain(truth_sub)
        truths = {int(r["seq"]): r for _, batch in truths for r in batch}
        if self.algorithm is None and attitudes:
            self.algorithm = attitudes[0][0]  # a foreign fusion service: follow the first one seen
        chosen = [(name, batch) for name, batch in attitudes if name == self.algorithm]
        records = {int(r["seq"]): r for _, batch in chosen for r in batch}
        if not records:
            return self.algorithm or "attitude", None, None
        common = set(records) & set(truths)
        seq = max(common) if common else max(records)
        return self.algorithm, records[seq], truths.get(seq)

    def unwatch(self) -> None:
        if self._data is not None:
            for sub in self._data:
                sub.undeclare()
            self._data = None

    @staticmethod
    def _drain(sub) -> list[tuple[str, np.ndarray]]:
        """Every (last key chunk, batch) waiting in a ring-buffered subscription, oldest first."""
        out = []
        while (sample := sub.try_recv()) is not None:
            try:
                _, batch = codec.decode(codec.payload_of(sample))
            except codec.CodecError:
                continue  # the services count malformed payloads; the monitor only displays
            if len(batch):
                out.append((str(sample.key_expr).rsplit("/", 1)[-1], batch))
        return out

    def line(self, gone: list[str] = (), keep_watching: bool = False) -> str:
        """One human line: fused roll/pitch against the truth of the same sample, the raw rate, what is gone;
        following the data stops once it shows an attitude, unless keep_watching (the lines come faster)."""
        algorithm, att, truth = self.sample()
        if att is not None and not keep_watching:
            self.unwatch()
        with self._lock:
            acq = self.status.get("acquire", {})
        if att is None:
            text = f"waiting for attitude ({algorithm})..."
        else:
            text = f"{algorithm} t={att['t_sensor_ns'] / 1e9:7.2f}s  roll {np.degrees(att['roll']):7.1f}°  " \
                   f"pitch {np.degrees(att['pitch']):7.1f}°"
            if truth is not None:
                r, p = roll_pitch_from_up(truth["up"])
                text += f"   (truth roll {np.degrees(r):7.1f}°  pitch {np.degrees(p):7.1f}°)"
        rate = acq.get("rates_hz", {}).get("samples_published")
        if rate and "acquire" not in gone:
            text += f"   raw {rate:.0f} Hz"
        detail = acq.get("detail", {})
        if "acquire" not in gone and detail.get("source") == "serial" and detail.get("state") != "connected":
            text += f"   serial port {detail.get('state')} for {detail.get('outage_s', 0):.1f} s"
        if gone:
            text += f"   GONE: {', '.join(gone)}"
        return text

    def close(self) -> None:
        self.unwatch()
        for s in self._subs:
            s.undeclare()
