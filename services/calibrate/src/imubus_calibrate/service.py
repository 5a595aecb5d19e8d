"""Live calibrate service: imu/<device>/raw -> imu/<device>/calibrated, measuring the zero rate first."""

import argparse
import threading

import numpy as np
import zenoh
from imubus_contract import codec, keys, messages
from imubus_contract.service import Service

from .convert import calibrate_batch, finite_rows
from .profiles import BoardProfile, calibration_id
from .zero_rate import CHANNELS, Stillness, Verdict, ZeroRateMeter


def describe_zero_rate(verdict: Verdict, datasheet: BoardProfile) -> str:
    """'XZ 1.2451 V (+4.6 counts vs datasheet), YZ ...' plus the window's stillness figures."""
    s = verdict.stats
    counts_per_v = datasheet.full_scale / datasheet.vref
    channels = ", ".join(f"{ch} {v:.4f} V ({(v - v0) * counts_per_v:+.1f} counts vs datasheet)"
                         for ch, v, v0 in zip(CHANNELS, s.zero_v, datasheet.gyro_zero_v))
    return (f"{channels}; gyro std {s.gyro_std_dps[0]:.3g}/{s.gyro_std_dps[1]:.3g} deg/s, "
            f"|acc| {s.acc_norm_min_g:.3f}..{s.acc_norm_max_g:.3f} g over "
            f"{s.duration_s:.3f} s ({s.n} samples)")


class LiveCalibration:
    """Per-batch conversion with the zero-rate state machine; thread-safe, no I/O but logging."""

    def __init__(self, svc: Service, profile: BoardProfile, still: Stillness, measure: bool = True):
        self.svc = svc
        self.datasheet = profile
        self.profile = profile  # the one in force: datasheet until the zero rate is measured
        self.calibration_id = 0
        self.meter = ZeroRateMeter(profile, still) if measure else None
        self._lock = threading.Lock()
        if self.meter:
            svc.log.info("measuring gyro zero rate: hold the device still (%g s window, %g s timeout)",
                         still.window_s, still.timeout_s)
        else:
            svc.log.warning("zero-rate measurement skipped: using the datasheet VzeroRate of profile %s",
                            profile.name)
        self._update_detail()

    @property
    def zero_rate_state(self) -> str:
        """'measuring', 'calibrated', 'timed_out' or 'skipped'."""
        return self.meter.state if self.meter else "skipped"

    def process(self, raw: np.ndarray) -> np.ndarray:
        """A decoded RAW batch -> the CALIBRATED batch to publish (non-finite samples dropped)."""
        with self._lock:
            if self.meter and self.meter.state == "measuring":
                self._measure(raw)
            extra = 0 if self.calibration_id else messages.ZERO_RATE_UNCALIBRATED
            out = calibrate_batch(raw, self.profile, self.calibration_id, extra)
        ok = finite_rows(out)
        if not ok.all():
            self.svc.drop("non_finite", f"{int((~ok).sum())} sample(s) with non-finite values", int((~ok).sum()))
            out = out[ok]
        return out

    def _measure(self, raw: np.ndarray) -> None:
        log = self.svc.log
        for verdict in self.meter.feed(raw["t_sensor_ns"] / 1e9, raw["counts"]):
            if not verdict.still:
                log.info("device moving (%s): retrying", verdict.reason)
        if self.meter.state == "calibrated":
            self.profile = self.datasheet.with_gyro_zero(self.meter.zero_v)
            self.calibration_id = calibration_id(self.profile)
            log.info("zero rate measured: %s; calibration_id %#010x",
                     describe_zero_rate(self.meter.result, self.datasheet), self.calibration_id)
        elif self.meter.state == "timed_out":
            log.warning("zero rate not measured: %s; keeping the datasheet values (%s) and flagging samples "
                        "zero_rate_uncalibrated", self.meter.timeout_message(),
                        ", ".join(f"{ch} {v:.4f} V" for ch, v in zip(CHANNELS, self.datasheet.gyro_zero_v)))
        self._update_detail()

    def _update_detail(self) -> None:
        detail = {
            "profile": self.datasheet.name,
            "zero_rate": self.zero_rate_state,
            "zero_rate_v": dict(zip(CHANNELS, self.profile.gyro_zero_v)),
            "datasheet_zero_rate_v": dict(zip(CHANNELS, self.datasheet.gyro_zero_v)),
            "calibration_id": self.calibration_id,
        }
        if self.meter:
            detail["zero_rate_elapsed_s"] = round(self.meter.elapsed_s, 3)
            if self.meter.last and not self.meter.last.still:
                detail["zero_rate_last_reason"] = self.meter.last.reason
        self.svc.detail = detail  # replaced whole: the status thread may be serialising the old one


def run(args: argparse.Namespace, profile: BoardProfile, still: Stillness) -> int:
    """Run the live service until SIGINT/SIGTERM or --duration; returns the exit code."""
    with Service("calibrate", args) as svc:
        cal = LiveCalibration(svc, profile, still, measure=not args.skip_zero_rate)
        pub = svc.session.declare_publisher(keys.calibrated(svc.device),
                                            congestion_control=zenoh.CongestionControl.BLOCK)

        def on_raw(sample: zenoh.Sample) -> None:
            try:
                _, raw = codec.decode(sample.payload.to_bytes(), expected=messages.Kind.RAW)
            except codec.CodecError as e:
                svc.drop("decode", str(e))
                return
            try:
                svc.count("samples_in", len(raw))
                out = cal.process(raw)
                if len(out):
                    pub.put(codec.encode(messages.Kind.CALIBRATED, out))
                    svc.count("samples_out", len(out))
                    svc.observe_latency(out["t_host_ns"])
            except Exception as e:  # keep serving; the failure is counted and logged
                svc.drop("internal", f"{type(e).__name__}: {e}", len(raw))

        sub = svc.session.declare_subscriber(keys.raw(svc.device), on_raw)
        svc.log.info("calibrating %s -> %s with profile %s", keys.raw(svc.device),
                     keys.calibrated(svc.device), profile.name)
        svc.wait()
        sub.undeclare()
        pub.undeclare()
    return 0
