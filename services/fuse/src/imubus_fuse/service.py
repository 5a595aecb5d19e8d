"""Live fusion: calibrated batches in on imu/<device>/calibrated, attitude batches out per algorithm."""

import dataclasses
import threading

import zenoh
from imubus_contract import codec, keys
from imubus_contract.codec import CodecError
from imubus_contract.messages import Kind
from imubus_contract.service import Service

from . import attitude
from .filters import Filter


class Pipeline:
    """One algorithm on the bus: its filter, the runner keeping time across batches, its publisher."""

    def __init__(self, svc: Service, filt: Filter):
        self.filter = filt
        self.runner = attitude.Runner(filt)
        self.key = keys.attitude(svc.device, filt.name)
        self.publisher = svc.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.samples = 0

    def process(self, batch) -> None:
        """Fuse one CALIBRATED batch and publish its ATTITUDE batch."""
        flags = batch["flags"]
        result = self.runner.run(batch["t_sensor_ns"], batch["gyro"], batch["acc"], flags)
        self.publisher.put(codec.encode(Kind.ATTITUDE, attitude.records(result, batch)))
        self.samples += len(batch)

    def status(self) -> dict:
        """Parameters and counts for the status report."""
        return {"key": self.key, "params": dataclasses.asdict(self.filter.params), "samples": self.samples,
                "rejected": dict(self.filter.rejected)}


def serve(args, filters: list[Filter]) -> int:
    """Run until stopped; one pipeline per filter, all fed from the same subscription."""
    with Service("fuse", args) as svc:
        pipelines = [Pipeline(svc, f) for f in filters]
        lock = threading.Lock()  # the filters are stateful: one batch at a time
        closed = False

        def report():
            svc.detail = {"algorithm": ",".join(p.filter.name for p in pipelines),
                          "algorithms": {p.filter.name: p.status() for p in pipelines}}

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                _, batch = codec.decode(sample.payload.to_bytes(), expected=Kind.CALIBRATED)
            except CodecError as e:
                svc.drop("decode", str(e))
                return
            if len(batch) == 0:
                svc.count("empty_batches")
                return
            with lock:
                if closed:
                    return
                for p in pipelines:
                    p.process(batch)
                svc.count("samples", len(batch))
                svc.count("batches")
                svc.observe_latency(batch["t_host_ns"])
                report()

        report()
        sub = svc.session.declare_subscriber(keys.calibrated(svc.device), on_sample)
        svc.log.info("fusing %s -> %s", keys.calibrated(svc.device), ", ".join(p.key for p in pipelines))
        try:
            svc.wait()
        finally:
            sub.undeclare()
            with lock:  # let a batch in flight finish before its publisher goes
                closed = True
                for p in pipelines:
                    p.publisher.undeclare()
    return 0
