"""Live fusion: calibrated batches in on imu/<device>/calibrated, attitude batches out per algorithm.

Several algorithms share one subscription. Each runs in its own worker thread fed by its own
bounded queue, so a slow algorithm loses batches (the oldest, counted) instead of holding up the
others, and an algorithm that raises is counted, logged and restarted from reset (disabled after
--max-failures failures) while the others keep publishing. A single algorithm has no other to hold
up: it runs in the subscriber's own thread, without the hand-off (a thread wake-up per batch, which
costs more than fusing a small batch).
"""

import dataclasses
import threading
import time
from collections import deque

import numpy as np
import zenoh
from imubus_contract import codec, keys, messages
from imubus_contract.codec import CodecError
from imubus_contract.messages import GAP, RESTART, Kind
from imubus_contract.sequence import SeqWatch
from imubus_contract.service import Service

from . import attitude
from .filters import Filter

STOP_DRAIN_S = 5.0  # at shutdown, how long the workers may take to fuse what is still queued
MOST_ATTITUDE = codec.max_records(Kind.ATTITUDE)  # records one payload holds


class BatchQueue:
    """A bounded FIFO of batches: putting into a full queue drops the oldest batch and returns it."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"a queue needs room for at least one batch, not {capacity}")
        self._items: deque = deque()
        self._capacity = capacity
        self._cond = threading.Condition()

    def put(self, item):
        """Append item; return the batch dropped to make room, or None."""
        with self._cond:
            dropped = self._items.popleft() if len(self._items) >= self._capacity else None
            self._items.append(item)
            self._cond.notify()
        return dropped

    def get(self, timeout: float):
        """The oldest item, or None after timeout seconds with nothing queued."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def get_all(self, timeout: float) -> list:
        """Every queued item, oldest first, or [] after timeout seconds with nothing queued."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class Handoff:
    """Counts a batch into the service's counters once every pipeline has finished with it."""

    def __init__(self, svc: Service, batch, pipelines: int):
        self.batch = batch
        self._svc = svc
        self._left = pipelines
        self._lock = threading.Lock()

    def done(self) -> None:
        """One pipeline has fused, dropped or failed this batch."""
        with self._lock:
            self._left -= 1
            last = self._left == 0
        if last:
            # After the pipelines' own figures: the status reads the counters before it builds the
            # detail, so a report that shows these samples counted also shows what became of them.
            self._svc.count("samples", len(self.batch))
            self._svc.count("batches")


class Pipeline:
    """One algorithm on the bus: its filter, runner and publisher, and its queue and worker thread unless it
    runs in the subscriber's thread (queue_batches None)."""

    def __init__(self, svc: Service, filt: Filter, queue_batches: int | None, max_failures: int):
        self.svc = svc
        self.filter = filt
        self.name = filt.name
        self.runner = attitude.Runner(filt)
        self.restarts = 0  # on a new calibration, by runners replaced after a failure
        self.stream_restarts = 0  # at a RESTART sample, by runners replaced after a failure
        self._params = (None, {})  # (params, their dict): asdict per batch would cost more than fusing it
        self.key = keys.attitude(svc.device, filt.name)
        self.publisher = svc.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.queue = BatchQueue(queue_batches) if queue_batches is not None else None
        self.max_failures = max_failures
        self.state = "running"
        self.samples = 0
        self.batches = 0
        self.dropped_batches = 0
        self.dropped_samples = 0
        self.failures = 0
        self.failed_samples = 0
        self.last_error = ""
        self._gap = False  # a batch was dropped: flag the next published sample GAP
        self._stopping = threading.Event()
        self.thread = (threading.Thread(target=self._work, name=f"fuse-{self.name}", daemon=True)
                       if self.queue is not None else None)

    def start(self) -> None:
        if self.thread is not None:
            self.thread.start()

    def offer(self, handoff: Handoff) -> None:
        """Queue a batch for the worker (from the subscriber's thread; never blocks on the filter)."""
        if self.state != "running":
            self._run([handoff])
            return
        dropped = self.queue.put(handoff)
        if dropped is not None:
            self.dropped_batches += 1
            self.dropped_samples += len(dropped.batch)
            self._gap = True
            self.svc.drop(f"{self.name}_queue_full", f"{self.name} is slower than its input: dropped the oldest "
                          f"queued batch ({len(dropped.batch)} samples)", len(dropped.batch))
            dropped.done()

    def stop(self) -> None:
        """Let the worker fuse what is queued, then end."""
        self._stopping.set()

    def _work(self) -> None:
        while True:
            # A worker that fell behind takes all it has queued as one batch: the cost per batch (Python
            # around the filter, a publication) is paid once, so it catches up instead of dropping.
            handoffs = self.queue.get_all(0.1)
            if not handoffs:
                if self._stopping.is_set():
                    return
                continue
            self._run(handoffs)

    def _run(self, handoffs: list[Handoff]) -> None:
        """Fuse these batches as one, or count them dropped if the algorithm is disabled (also while queued)."""
        try:
            batch = handoffs[0].batch if len(handoffs) == 1 else np.concatenate([h.batch for h in handoffs])
            if self.state == "running":
                self._process(batch, len(batch), len(handoffs))
            else:
                self.svc.drop(f"{self.name}_disabled", f"{self.name} is disabled: {self.last_error}", len(batch))
        finally:
            for h in handoffs:
                h.done()

    def fuse(self, batch, n: int) -> None:
        """Fuse n CALIBRATED records (an array, or a checked payload) now, in the caller's thread, and count them
        (the one algorithm of a service)."""
        if self.state != "running":
            self.svc.drop(f"{self.name}_disabled", f"{self.name} is disabled: {self.last_error}", n)
        elif self._process(batch if n <= MOST_ATTITUDE else attitude.as_array(batch), n,
                           counts=(("samples", n), ("batches", 1))):
            return  # counted with the latency
        self.svc.count("samples", n)
        self.svc.count("batches")

    def _process(self, batch, n: int, batches: int = 1, counts: tuple = ()) -> bool:
        """Fuse n CALIBRATED samples (an array, or a payload of at most MOST_ATTITUDE) and publish their attitude;
        whether they were (then counts, (name, n) pairs, are added to the service's counters with their latency)."""
        first = not self.batches
        for a in range(0, n, MOST_ATTITUDE):  # one payload, unless a worker merged more than one holds
            part = batch[a:a + MOST_ATTITUDE] if n > MOST_ATTITUDE else batch
            payload = codec.new_payload(Kind.ATTITUDE, n if part is batch else len(part))
            try:
                self.runner.fuse(part, payload)  # filled in place
            except Exception as e:  # the algorithm's own fault: it must not take the service down
                self._failed(n - a, e)
                return False
            if self._gap or first:
                flags = codec.records(payload)["flags"]
                if self._gap:
                    flags[0] |= GAP
                    self._gap = False
                if first:
                    flags[0] |= RESTART  # this stream begins here
                    first = False
            self.publisher.put(payload)
        self.samples += n
        self.batches += batches
        # After the pipeline's own figures, as Handoff counts: a status that shows the samples counted shows them here.
        self.svc.observe_latency(codec.t_host_ns(batch), counts)
        return True

    def _failed(self, n: int, error: Exception) -> None:
        """Count and log the failure of n samples; restart the algorithm from reset, or disable it after
        max_failures."""
        self.failures += 1
        self.failed_samples += n
        self.last_error = f"{type(error).__name__}: {error}"
        self.svc.drop(f"{self.name}_failed", f"{self.name} raised on a batch of {n} samples "
                      f"(failure {self.failures}): {self.last_error}", n)
        if self.failures == 1:
            self.svc.log.error("%s failed", self.name, exc_info=error)
        if self.max_failures and self.failures >= self.max_failures:
            self.state = "disabled"
            self.svc.log.error("%s disabled after %d failures; the other algorithms carry on",
                               self.name, self.failures)
            return
        try:
            self.restarts += self.runner.restarts
            self.stream_restarts += self.runner.stream_restarts
            self.runner = attitude.Runner(self.filter)  # resets the filter: it starts again from the next sample
            self._gap = True
        except Exception as e:
            self.state = "disabled"
            self.svc.log.error("%s disabled: its reset raised %s: %s", self.name, type(e).__name__, e)

    def _params_dict(self) -> dict:
        params = self.filter.params  # frozen, but replaced when the stream turns out to lack a Z gyro
        if self._params[0] is not params:
            self._params = (params, dataclasses.asdict(params))
        return self._params[1]

    def status(self) -> dict:
        """Parameters and counts for the status report."""
        return {"key": self.key, "state": self.state, "params": self._params_dict(),
                "samples": self.samples, "batches": self.batches,
                "queued_batches": len(self.queue) if self.queue is not None else 0,
                "dropped_batches": self.dropped_batches, "dropped_samples": self.dropped_samples,
                "failures": self.failures, "failed_samples": self.failed_samples, "last_error": self.last_error,
                "restarts_on_new_calibration": self.restarts + self.runner.restarts,
                "restarts_on_stream_restart": self.stream_restarts + self.runner.stream_restarts,
                "rejected": dict(self.filter.rejected)}


def warm(filt: Filter) -> None:
    """Load the compiled code live batches take, on throwaway filters of the same kind: payloads as a service's
    one algorithm fuses them (the first starts the filter, the next goes on), and arrays as a worker merges
    them. Compiling on the first live batch stalls the stream."""
    batch = messages.empty(Kind.CALIBRATED, 4)
    batch["t_sensor_ns"] = batch["t_host_ns"] = np.arange(1, 5) * 5_000_000
    batch["acc"] = (0.0, 0.0, 9.80665)
    merged = np.concatenate([batch, batch])
    merged["t_sensor_ns"] = np.arange(1, 9) * 5_000_000
    try:
        runner = attitude.Runner(type(filt)(filt.params))
        for i in range(len(batch)):  # at a sample per message, as at 1 kHz
            runner.fuse(codec.encode(Kind.CALIBRATED, batch[i:i + 1]), codec.new_payload(Kind.ATTITUDE, 1))
        attitude.Runner(type(filt)(filt.params)).fuse(merged)
    except Exception:  # a filter that fails is counted and handled when it fails live, not here
        return


def serve(args, filters: list[Filter]) -> int:
    """Run until stopped; one pipeline per filter, all fed from the same subscription."""
    queue_batches = getattr(args, "queue_batches", 256)
    max_failures = getattr(args, "max_failures", 10)
    with Service("fuse", args) as svc:
        # One algorithm runs in the subscriber's thread; several get a queue and a worker each.
        queued = queue_batches if len(filters) > 1 else None
        pipelines = [Pipeline(svc, f, queued, max_failures) for f in filters]
        svc.detail = lambda: {"algorithm": ",".join(p.name for p in pipelines),
                              "algorithms": {p.name: p.status() for p in pipelines}}
        alone = pipelines[0] if queued is None else None  # fused in the subscriber's thread, without a hand-off
        closed = False
        busy = threading.Lock()  # held while a sample is handled: shutdown waits for it
        seqs = SeqWatch()

        def on_sample(sample: zenoh.Sample) -> None:
            with busy:
                if closed:
                    return
                try:
                    payload = codec.payload_of(sample)
                    n = codec.check(payload, Kind.CALIBRATED)
                except CodecError as e:
                    svc.drop("decode", str(e))
                    return
                if n == 0:
                    svc.count("empty_batches")
                    return
                # One sample that goes on is told from its payload at once, and fused from it: no array is made.
                batch = payload
                if n != 1 or not seqs.follows(*codec.first_seq_and_flags(payload)):
                    batch = codec.decode(payload)[1]  # writable: follow() flags GAP and RESTART in it
                    svc.count_seen(seqs.follow(batch))
                if alone is not None:
                    alone.fuse(batch, n)
                    return
                handoff = Handoff(svc, codec.decode(payload)[1] if batch is payload else batch, len(pipelines))
                for p in pipelines:
                    p.offer(handoff)

        for p in pipelines:
            warm(p.filter)
            p.start()
        sub = svc.session.declare_subscriber(keys.calibrated(svc.device), on_sample)
        how = f"a queue of {queue_batches} batches each" if queued else "in the subscriber's thread"
        svc.log.info("fusing %s -> %s (%s)", keys.calibrated(svc.device), ", ".join(p.key for p in pipelines), how)
        try:
            svc.wait()
        finally:
            sub.undeclare()
            with busy:
                closed = True
            for p in pipelines:
                p.stop()
            deadline = time.monotonic() + STOP_DRAIN_S
            for p in pipelines:
                if p.thread is not None:
                    p.thread.join(max(0.0, deadline - time.monotonic()))
                if p.thread is not None and p.thread.is_alive():
                    svc.log.warning("%s did not finish its %d queued batches within %.0f s; leaving them",
                                    p.name, len(p.queue), STOP_DRAIN_S)
                else:
                    p.publisher.undeclare()
    return 0
