"""The replay source on the bus: a recording's batches on the live keys, paced, under flow control.

docs/replay.md says what a replay publishes and why. In short: each recorded batch is published
as it was recorded (same seq, t_sensor_ns, flags and batch boundaries, so calibrate and fuse
compute what they computed then), with t_host_ns moved onto the replay's clock (pacing.ReplayClock)
and its first sample of every lap flagged RESTART. The stream batches wait for the flow-control
window (flow.FlowGate) at every speed, so a consumer slower than the replay holds it up instead of
dropping what it cannot take.
"""

import json
import math
import struct
import threading
import time

import zenoh
from imubus_contract import codec, keys, messages
from imubus_contract.codec import HEADER_SIZE, MAGIC
from imubus_contract.messages import RESTART, Kind
from imubus_contract.service import Service

from .flow import FlowGate
from .pacing import HostTimes, ReplayClock
from .replay_input import Clip, ReplayInput

DISCOVER_S = 2.5  # at the start, how long to wait for the status of the services alive (they report each second)
_TICK_S = 0.05  # how often a wait for consumers checks for a stop and for consumers given up
_DETAIL_EVERY_S = 0.1  # the status detail is refreshed this often
_SAY_WAITING_S = 5.0  # waiting this long for a consumer is logged
_HEADER = struct.Struct("<4sBBHI")


def last_t_host(payload: bytes) -> int | None:
    """t_host_ns of the last record of an imubus payload, read from its bytes (None if it is not one)."""
    if len(payload) < HEADER_SIZE:
        return None
    magic, _, _, size, count = _HEADER.unpack_from(payload)
    end = HEADER_SIZE + count * size
    if magic != MAGIC or count == 0 or size < 24 or len(payload) != end:
        return None
    return struct.unpack_from("<q", payload, end - size + 16)[0]


class Consumers:
    """Follows the final consumers of the replayed stream on the bus and feeds the gate (thread-safe).

    Waited for: every imu/<device>/attitude/* key, and imu/<device>/calibrated when raw is
    replayed. A service announces its keys in its status (fuse: detail.algorithms.*.key of its
    running algorithms; calibrate: its calibrated key), so they are awaited before their first
    output; a key that publishes without being announced (a foreign service) is awaited from then on.
    A service whose liveliness token goes is no longer waited for, and when raw is replayed and
    calibrate goes, nothing downstream can follow: every key is let go until it publishes again.
    """

    def __init__(self, svc: Service, gate: FlowGate, streams: str):
        self.svc = svc
        self.gate = gate
        self.raw = streams == "raw"
        self.cond = threading.Condition()
        self.alive: set[str] = set()
        self.reported: set[str] = set()  # services whose status has been seen
        self.offered: dict[str, set[str]] = {}  # service -> keys its last status announced
        self.keys_of: dict[str, set[str]] = {}  # service -> the keys of it waited for
        self.given_up = 0
        self.waited_s = 0.0
        dev = svc.device
        self._prefix = f"{keys.ROOT}/{dev}/attitude/"
        self._calibrated = keys.calibrated(dev)
        s = svc.session
        self._subs = [s.declare_subscriber(keys.attitude(dev, keys.ANY), self._on_data),
                      s.declare_subscriber(keys.status(dev, keys.ANY), self._on_status),
                      s.liveliness().declare_subscriber(keys.alive(dev, keys.ANY), self._on_alive, history=True)]
        if self.raw:
            self._subs.append(s.declare_subscriber(self._calibrated, self._on_data))

    # -- from the bus (Zenoh's threads) -------------------------------------------------------------
    def _on_data(self, sample: zenoh.Sample) -> None:
        try:
            t_end = last_t_host(codec.payload_of(sample))
        except codec.CodecError:
            return  # over the size limit: no stage would have produced it
        if t_end is None:
            return
        with self.cond:
            self.gate.done(str(sample.key_expr), t_end, time.monotonic())
            self.cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            report = json.loads(codec.payload_of(sample))
            service = str(report["service"])
            detail = report.get("detail") or {}
        except (ValueError, KeyError, TypeError, AttributeError):
            return  # not a status report this watcher can read: its keys are awaited once they publish
        if service == self.svc.name:
            return
        offered = set()
        algorithms = detail.get("algorithms") if isinstance(detail, dict) else None
        if isinstance(algorithms, dict):
            offered = {a["key"] for a in algorithms.values() if isinstance(a, dict) and a.get("state") == "running"
                       and isinstance(a.get("key"), str) and a["key"].startswith(self._prefix)}
        if service == "calibrate" and self.raw:
            offered = {self._calibrated}
        if report.get("state") == "stopped":
            offered = set()
        with self.cond:
            self.reported.add(service)
            self.offered[service] = offered
            self._apply(service)
            self.cond.notify_all()

    def _apply(self, service: str) -> None:
        """Wait for the keys a service offers, those it no longer offers let go (call with the lock held)."""
        wanted = self.offered.get(service, set())
        if self.raw and service != "calibrate" and "calibrate" not in self.alive:
            wanted = set()  # nothing calibrates what it would fuse
        old = self.keys_of.get(service, set())
        now = time.monotonic()
        for k in old - wanted:
            self.gate.forget(k)
        for k in wanted - old:
            self.gate.expect(k, now)
        self.keys_of[service] = wanted

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._arrived(service)
            else:
                self.alive.discard(service)
                self.reported.discard(service)
                self.offered.pop(service, None)
                gone = set(self.keys_of.pop(service, set()))
                if service == "calibrate" and self.raw:
                    gone |= set(self.gate.consumers)  # nothing is calibrated any more: no output can follow
                    for other in self.keys_of:
                        self.keys_of[other] = set()
                for k in gone:
                    self.gate.forget(k)
                if gone:
                    self.svc.log.info("%s is gone: not waiting for %s", service, ", ".join(sorted(gone)))
            self.cond.notify_all()

    def _arrived(self, service: str) -> None:
        """A service is alive (call with the lock held)."""
        self.alive.add(service)
        if service == "calibrate":
            for other in list(self.offered):
                self._apply(other)  # fuse's keys, offered before calibrate was seen, now count

    # -- for the publishing loop --------------------------------------------------------------------
    def discover(self, timeout_s: float, stop: threading.Event) -> None:
        """Wait (up to timeout_s) for the status of every service alive, so their keys are known first.

        Who is alive is asked first: the liveliness subscriber's history may still be on its way, and
        a replay that started before it knew of fuse or calibrate would flood their queues.
        """
        deadline = time.monotonic() + timeout_s
        try:
            replies = self.svc.session.liveliness().get(keys.alive(self.svc.device, keys.ANY), timeout=timeout_s)
            present = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        except zenoh.ZError as e:
            self.svc.log.warning("flow control: cannot ask which services are alive (%s)", e)
            present = set()
        with self.cond:
            for service in present - self.alive:
                self._arrived(service)
            while not stop.is_set() and time.monotonic() < deadline:
                if not (self.alive - {self.svc.name}) - self.reported:
                    break
                self.cond.wait(_TICK_S)
            waiting = sorted(self.gate.consumers)
        if waiting:
            self.svc.log.info("flow control: waiting for %s", ", ".join(waiting))

    def sent(self, t_end_ns: int) -> None:
        """A stream batch ending at t_end_ns was published."""
        with self.cond:
            self.gate.send(t_end_ns, time.monotonic())

    def wait_open(self, stop: threading.Event) -> None:
        """Block until the window has room (or a stop); consumers stuck for the timeout are given up."""
        with self.cond:
            if self.gate.open():
                return
            start = said = time.monotonic()
            while not self.gate.open() and not stop.is_set():
                self.cond.wait(_TICK_S)
                now = time.monotonic()
                for key in self.gate.expire(now):
                    self.given_up += 1
                    self.svc.count("flow_consumers_given_up")
                    self.svc.log.warning("flow control: no progress from %s for %g s; not waiting for it any more "
                                         "(until it publishes again)", key, self.gate.timeout_s)
                if now - said >= _SAY_WAITING_S:
                    said = now
                    self.svc.log.info("flow control: waiting for %s (%d batches in flight)",
                                      ", ".join(self.gate.laggards()), self.gate.in_flight())
            self.waited_s += time.monotonic() - start

    def drain(self, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until every consumer is through what was published (True), at most timeout_s."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.gate.in_flight() and not stop.is_set():
                now = time.monotonic()
                if now >= deadline:
                    return False
                self.gate.expire(now)
                self.cond.wait(min(_TICK_S, deadline - now))
            return self.gate.in_flight() == 0

    def detail(self) -> dict:
        """Flow-control figures for the status."""
        with self.cond:
            return {"in_flight": self.gate.in_flight(), "window": self.gate.window,
                    "consumers": sorted(self.gate.consumers), "waiting_for": self.gate.laggards() if
                    not self.gate.open() else [], "waited_s": round(self.waited_s, 3),
                    "given_up": self.given_up}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def publish_replay(svc: Service, rin: ReplayInput, args, await_subscriber) -> None:
    """Publish the input onto the live keys, lap after lap with --loop, until it ends, a stop or --duration."""
    options = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    stream_key = keys.raw(svc.device) if rin.streams == "raw" else keys.calibrated(svc.device)
    pubs = {rin.kind: svc.session.declare_publisher(stream_key, **options)}
    if rin.truth:
        pubs[Kind.TRUTH] = svc.session.declare_publisher(keys.truth(svc.device), **options)
    gate = FlowGate(args.window, args.consumer_timeout)
    consumers = Consumers(svc, gate, rin.streams)
    speed = args.speed
    detail = {"source": "replay", "input": rin.path, "format": rin.format, "streams": rin.streams,
              "speed": "max" if math.isinf(speed) else speed, "loop": args.loop, "lap": 0,
              "samples_published": 0, "position_s": 0.0, "problems": rin.problems, "skipped": {}}
    svc.detail = dict(detail, flow=consumers.detail())
    svc.ready()
    svc.log.info("replaying %s at %s", rin.describe(), "max speed" if math.isinf(speed) else f"speed {speed:g}")
    try:
        await_subscriber(svc, pubs[rin.kind], args.wait_subscriber)
        consumers.discover(DISCOVER_S, svc.stop_event)
        _run(svc, rin, args, pubs, consumers, detail)
        if not svc.stop_event.is_set() and not consumers.drain(args.consumer_timeout, svc.stop_event):
            svc.log.warning("flow control: %s did not finish the last batches within %g s",
                            ", ".join(consumers.gate.laggards()), args.consumer_timeout)
    finally:
        svc.detail = dict(detail, skipped=dict(rin.skipped), flow=consumers.detail())
        consumers.close()
        for p in pubs.values():
            p.undeclare()


def _run(svc: Service, rin: ReplayInput, args, pubs: dict, consumers: Consumers, detail: dict) -> None:
    """The laps of a replay."""
    stop = svc.stop_event
    deadline = math.inf if args.duration is None else time.monotonic() + args.duration
    start_s, start_wall = time.monotonic(), time.time_ns()
    times = {kind: HostTimes() for kind in pubs}  # across laps too: t_host_ns only ever goes forward
    began = time.monotonic()
    published = 0
    next_detail = 0.0
    lap = 0
    while not stop.is_set():
        clip = Clip(args.start, args.end)
        clock = None
        first = set(pubs)  # the kinds whose first sample of this lap is still to come
        samples, last_ns = 0, None
        for payload in rin.payloads():
            records = clip.select(payload.records)
            if clip.ended and not len(records):
                break
            if not len(records):
                continue
            if clock is None:
                clock = ReplayClock(args.speed, int(records["t_host_ns"][0]), start_s, start_wall)
                if lap == 0 and args.start == 0 and not records["flags"][0] & RESTART:
                    svc.log.warning("the recording begins in mid-stream (its first sample is not flagged RESTART): "
                                    "calibrate and fuse start afresh here, so their output may differ from the "
                                    "recorded one for a while")
            recorded_end = int(records["t_host_ns"][-1])
            wait = clock.due(recorded_end) - time.monotonic()
            if wait > 0 and stop.wait(min(wait, max(deadline - time.monotonic(), 0.0))):
                break
            stream = payload.kind == rin.kind
            if stream:
                consumers.wait_open(stop)
            if stop.is_set() or time.monotonic() >= deadline:
                stop.set()
                break
            records = messages.copy(records)
            records["t_host_ns"] = times[payload.kind].stamp(clock.restamp(records["t_host_ns"], time.time_ns()))
            if payload.kind in first:
                records["flags"][0] |= RESTART  # each lap begins a stream: downstream starts afresh, not a loss
                first.discard(payload.kind)
            if stream:  # before the put: a fast consumer's answer may arrive before put() returns
                consumers.sent(int(records["t_host_ns"][-1]))
            pubs[payload.kind].put(codec.encode(payload.kind, records))
            if stream:
                samples += len(records)
                published += len(records)
                last_ns = recorded_end
                svc.count("samples_published", len(records))
            else:
                svc.count("truth_published", len(records))
            now = time.monotonic()
            if now >= next_detail:
                next_detail = now + _DETAIL_EVERY_S
                detail.update(lap=lap + 1, samples_published=published, position_s=round(
                    (recorded_end - clip.t0_ns) / 1e9, 3))
                svc.detail = dict(detail, skipped=dict(rin.skipped), flow=consumers.detail())
        for problem in rin.problems:
            if lap == 0:
                svc.log.warning("%s: %s; replayed what came before", rin.path, problem)
        if lap == 0 and rin.report is not None:
            svc.log.info("%s", rin.report.describe())
        lap += 1
        detail.update(lap=lap, samples_published=published)
        if samples == 0:
            if not stop.is_set():
                svc.log.warning("nothing to replay between --start %g and --end %s", args.start,
                                "the end" if args.end is None else f"{args.end:g}")
            break
        if not args.loop or stop.is_set():
            break
        start_s, start_wall = clock.next_lap(last_ns, samples)
        svc.count("laps")
    elapsed = time.monotonic() - began
    if not stop.is_set():
        svc.log.info("replay done: %d samples in %.3f s (%.0f samples/s), %d lap%s", published, elapsed,
                     published / max(elapsed, 1e-9), lap, "" if lap == 1 else "s")
