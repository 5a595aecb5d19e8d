"""Live calibrate service: imu/<device>/raw -> imu/<device>/calibrated, with zero rate, bias and queryables."""

import argparse
import json
import threading
from pathlib import Path

import numpy as np
import zenoh
from imubus_contract import codec, keys, messages
from imubus_contract.sequence import SeqWatch
from imubus_contract.service import Service

from .bias import BiasParams, BiasTracker
from .calibration import Calibration, default_dir, default_path
from .convert import Conversion, finite_rows
from .profiles import Profile
from .stillness import StillLimits, assess
from .zero_rate import TIMEOUT_S, Verdict, ZeroRateMeter, channel_labels


def format_zero(value: float, profile: Profile) -> str:
    """A zero level in the profile's raw unit: '1.2451 V' or '-12.3 counts'."""
    return f"{value:.4f} V" if profile.raw_gyro_unit == "V" else f"{value:.1f} counts"


def describe_zero_rate(verdict: Verdict, datasheet: Profile) -> str:
    """'XZ 1.2451 V (+4.6 counts vs datasheet), YZ ...' plus the window's rest figures."""
    s = verdict.stats
    channels = ", ".join(
        f"{ch} {format_zero(v, datasheet)} ({(v - v0) * datasheet.counts_per_raw_unit:+.1f} counts vs datasheet)"
        for ch, v, v0 in zip(channel_labels(datasheet), s.zero, datasheet.gyro_zero))
    stds = "/".join(f"{x:.3g}" for x in s.gyro_std_dps)
    return (f"{channels}; gyro std {stds} deg/s, acc direction turned {s.turn_deg:.2f} deg, "
            f"|acc| {s.acc_norm_min_g:.3f}..{s.acc_norm_max_g:.3f} g over {s.duration_s:.3f} s ({s.n} samples)")


def _dps(values) -> str:
    return " ".join(f"{axis} {v:+.3f}" for axis, v in zip("xyz", values)) + " deg/s"


class LiveCalibration:
    """Per-batch conversion with the zero-rate state machine and bias tracking; thread-safe.

    The calibration in force is the loaded file (or none: the profile alone) until a zero-rate
    measurement succeeds; each success makes a new calibration (the loaded one with the new gyro
    zero), saved in save_dir, whose bus_id goes on the following samples.
    """

    def __init__(self, svc: Service, profile: Profile, still: StillLimits, calibration: Calibration | None = None,
                 measure: bool = True, save_dir: Path | None = None, bias: BiasParams | None = BiasParams(),
                 timeout_s: float = TIMEOUT_S):
        self.svc = svc
        self.datasheet = profile
        self.still = still  # what counts as at rest, for the zero rate and the bias tracking alike
        self.timeout_s = timeout_s
        self.save_dir = save_dir
        self.calibration = calibration
        self.calibration_file: str | None = None
        self.conversion = Conversion(profile, calibration)  # ValueError if the calibration does not fit
        self.zero_rate_state = "skipped"  # measuring, calibrated, timed_out or skipped
        self.meter: ZeroRateMeter | None = None
        self.tracker = (BiasTracker(axes=(True, True, self.conversion.has_z), params=bias, limits=still)
                        if bias is not None else None)
        self._bias_state = None
        self._rest = None  # the bias tracker's work on the last payload, left until it is sent (finish())
        self.seqs = SeqWatch()  # the input's seq
        self._lock = threading.Lock()
        log = svc.log
        if calibration is not None:
            zero = ("its gyro zero " + ", ".join(
                f"{ch} {format_zero(v, profile)}"
                for ch, v in zip(channel_labels(profile), self.conversion.profile.gyro_zero))
                    if calibration.gyro is not None else "no gyro zero (the datasheet's serves)")
            log.info("calibration %s in force (board %s, methods %s; %s; calibration_id %#010x)",
                     calibration.id, calibration.board, ", ".join(calibration.methods), zero, calibration.bus_id)
        if measure:
            self._start_measurement("start-up")
        else:
            log.warning("zero-rate measurement skipped: using the %s", self._zero_source())
        if self.tracker is None:
            log.info("bias tracking off")
        svc.detail = self.detail  # built when a status is published
        warm(self.conversion, still)

    # -- the stream ---------------------------------------------------------------------------------
    def process(self, raw_payload: bytes, n: int) -> tuple[bytearray, int]:
        """A RAW payload of n records (codec.check) -> the CALIBRATED payload to publish and its record count
        (non-finite samples dropped); GAP and RESTART flag what the input's seq showed. At a sample per message
        no array is made unless something is wrong: the compiled call reads and writes the payloads. Call
        finish() once the payload is sent."""
        with self._lock:
            if self._rest is not None:  # tested first: even a call that does nothing costs a live stage, woken
                self._catch_up()
            measuring = self.zero_rate_state == "measuring"
            if measuring:
                self._measure(codec.records(raw_payload))
            extra = 0 if self._zero_measured() else messages.ZERO_RATE_UNCALIBRATED
            payload = codec.new_payload(messages.Kind.CALIBRATED, n)
            tracking = self.tracker is not None and not measuring
            if tracking:  # the conversion, the bias tracker and the seq in one call, as a sample a message needs
                non_finite, followed, bias_state, self._rest = self.conversion.fill_and_track(
                    raw_payload, payload, extra, self.tracker, self.seqs.state)
            else:
                non_finite = self.conversion.fill(codec.records(raw_payload), codec.records(payload), extra)
                followed = n == 1 and self.seqs.follows(*codec.first_seq_and_flags(payload))
            if not followed:  # the flags come with the records: flagged in payload
                self.svc.count_seen(self.seqs.follow(codec.records(payload)))
            if non_finite:
                self.svc.drop("non_finite", f"{non_finite} sample(s) with non-finite values", non_finite)
                out = codec.records(payload)
                kept = out[finite_rows(out)]
                payload, n = codec.new_payload(messages.Kind.CALIBRATED, len(kept)), len(kept)
                out = codec.records(payload)
                out[:] = kept
                if tracking:
                    self.tracker.correct(out)
                    bias_state = self.tracker.state
            if tracking:
                if bias_state != self._bias_state:
                    self._log_bias_state()
            elif self.tracker is not None:
                codec.records(payload)["gyro"] -= self.tracker.bias  # held while the zero rate is measured
        return payload, n

    def finish(self) -> None:
        """What process() left of the bias tracker's work until its payload was sent (a rest window's assessment:
        0.1 to 0.2 ms every tenth of a window, which would have held that sample back); process() does it first
        if it was not."""
        if self._rest is not None:  # only process() sets it, and the caller runs the two in turn: no lock to see it
            with self._lock:
                self._catch_up()

    def _catch_up(self) -> None:
        if self._rest is not None:
            rest, self._rest = self._rest, None
            rest()
            self._log_bias_state()

    # -- zero rate ----------------------------------------------------------------------------------
    def request_zero_rate(self, start: bool = True) -> dict:
        """The reply of the zero_rate queryable; starts a measurement if asked and none is running."""
        with self._lock:
            self._catch_up()
            if start and self.zero_rate_state != "measuring":
                self._start_measurement("requested over " + keys.calibration_zero_rate(self.svc.device))
            return self._zero_rate_reply()

    def _zero_rate_reply(self) -> dict:
        """{"state", "window_s", "elapsed_s"} of the current (or last) zero-rate measurement."""
        elapsed = self.meter.elapsed_s if self.meter else 0.0
        return {"state": self.zero_rate_state, "window_s": self.still.window_s, "elapsed_s": round(elapsed, 3)}

    def _start_measurement(self, why: str) -> None:
        self.meter = ZeroRateMeter(self.conversion, self.still, self.timeout_s)
        self.zero_rate_state = "measuring"
        self.svc.log.info("measuring gyro zero rate (%s): hold the device still (%g s window, %g s timeout)",
                          why, self.still.window_s, self.timeout_s)
        if self.tracker is not None:
            self.svc.log.info("bias tracking paused while the zero rate is measured (bias held at %s)",
                              _dps(self.tracker.bias_dps))

    def _measure(self, raw: np.ndarray) -> None:
        log = self.svc.log
        for verdict in self.meter.feed(raw["t_sensor_ns"] / 1e9, raw["counts"]):
            if not verdict.still:
                log.info("device moving (%s): retrying", verdict.reason)
        if self.meter.state == "calibrated":
            self.zero_rate_state = "calibrated"
            self._adopt(self.meter)
        elif self.meter.state == "timed_out":
            self.zero_rate_state = "timed_out"
            flagged = "" if self._zero_measured() else " and flagging samples zero_rate_uncalibrated"
            log.warning("zero rate not measured: %s; keeping the %s%s", self.meter.timeout_message(),
                        self._zero_source(), flagged)
            self._resume_bias(reset=False)

    def _adopt(self, meter: ZeroRateMeter) -> None:
        """Put a measured zero rate in force: a new calibration, saved, and a fresh bias."""
        log = self.svc.log
        measured = Calibration.new(self.datasheet.name, self.svc.device, ["zero-rate"], gyro_zero=meter.zero,
                                   gyro_slots=self.conversion.profile.gyro_slots)
        new = self.calibration.merged(measured) if self.calibration is not None else measured
        previous = self.calibration.id if self.calibration is not None else "none (profile only)"
        self.calibration = new
        self.conversion = Conversion(self.datasheet, new)
        log.info("zero rate measured: %s; calibration %s (calibration_id %#010x) in force, replacing %s",
                 describe_zero_rate(meter.result, self.datasheet), new.id, new.bus_id, previous)
        path = default_path(self.svc.device, new.id, self.save_dir)
        try:
            self.calibration_file = str(new.save(path))
            log.info("saved calibration %s to %s", new.id, self.calibration_file)
        except OSError as e:
            self.svc.count("save_errors")
            log.error("could not save calibration %s to %s: %s (it stays in force for this run)",
                      new.id, path, e.strerror or e)
        self._resume_bias(reset=True)

    def _resume_bias(self, reset: bool) -> None:
        if self.tracker is None:
            return
        if reset:
            self.tracker.reset()
            self.svc.log.info("bias tracking resumed from zero: the new zero rate includes the bias")
        else:
            self.tracker.reset(self.tracker.bias)
            self.svc.log.info("bias tracking resumed (bias %s)", _dps(self.tracker.bias_dps))
        self._bias_state = None

    def _zero_measured(self) -> bool:
        """Whether the gyro zero in force was measured (in this run or in the calibration file)."""
        return self.calibration is not None and self.calibration.gyro is not None

    def _zero_source(self) -> str:
        p = self.conversion.profile
        values = ", ".join(f"{ch} {format_zero(v, p)}" for ch, v in zip(channel_labels(p), p.gyro_zero))
        if self._zero_measured():
            return f"gyro zero of calibration {self.calibration.id} ({values})"
        return f"datasheet gyro zero of profile {self.datasheet.name} ({values})"

    # -- bias ---------------------------------------------------------------------------------------
    def _log_bias_state(self) -> None:
        tr, log = self.tracker, self.svc.log
        state, before = tr.state, self._bias_state
        if state == before:
            return
        self._bias_state = state
        p = tr.params
        if state == "tracking":
            log.info("bias tracking: at rest for %g s, following the gyro bias (now %s)", p.rest_s,
                     _dps(tr.bias_dps))
        elif state == "clamped":
            log.warning("bias tracking stopped: |bias| reached the %g deg/s limit (%s); the zero rate is far off: "
                        "measure it again (query %s)", p.max_bias_dps, _dps(tr.bias_dps),
                        keys.calibration_zero_rate(self.svc.device))
        elif before == "tracking":
            log.info("bias tracking: not at rest (%s); bias held at %s", tr.reason, _dps(tr.bias_dps))
        else:
            log.debug("bias tracking: %s (%s)", state, tr.reason or "at rest")

    def bias_tracking_state(self) -> str:
        """'off', 'paused' (zero rate being measured), or the tracker's state."""
        if self.tracker is None:
            return "off"
        return "paused" if self.zero_rate_state == "measuring" else self.tracker.state

    # -- reports ------------------------------------------------------------------------------------
    def calibration_reply(self) -> dict:
        """The reply of the calibration queryable."""
        with self._lock:
            cal = self.calibration
            return {
                "id": cal.id if cal else None,
                "bus_id": cal.bus_id if cal else 0,
                "board": self.datasheet.name,
                "methods": list(cal.methods) if cal else [],
                "calibration": cal.to_toml() if cal else None,
                "zero_rate": self.zero_rate_state,
                "bias_dps": self.tracker.bias_dps if self.tracker else [0.0, 0.0, 0.0],
                "bias_tracking": self.bias_tracking_state(),
            }

    def detail(self) -> dict:
        """The status detail: the calibration, zero rate and bias tracking in force."""
        with self._lock:
            self._catch_up()
            return self._detail()

    def _detail(self) -> dict:
        p, cal = self.conversion.profile, self.calibration
        labels = channel_labels(p)
        detail = {
            "profile": self.datasheet.name,
            "calibration": cal.id if cal else None,
            "calibration_id": self.conversion.calibration_id,
            "calibration_file": self.calibration_file,
            "zero_rate": self.zero_rate_state,
            "gyro_zero": dict(zip(labels, p.gyro_zero)),
            "datasheet_gyro_zero": dict(zip(labels, self.datasheet.gyro_zero)),
            "gyro_zero_unit": p.raw_gyro_unit,
            "bias_tracking": self.bias_tracking_state(),
        }
        if self.meter:
            detail["zero_rate_elapsed_s"] = round(self.meter.elapsed_s, 3)
            if self.meter.last and not self.meter.last.still:
                detail["zero_rate_last_reason"] = self.meter.last.reason
        if self.tracker is not None:
            detail["bias_dps"] = [round(b, 4) for b in self.tracker.bias_dps]
            detail["bias_rest_s"] = round(self.tracker.rest_time_s, 2)
            if self.tracker.reason:
                detail["bias_reason"] = self.tracker.reason
        return detail


def warm(conversion: Conversion, still: StillLimits) -> None:
    """Load (or, without numba's cache, compile) what a live message runs, now rather than in the stream:
    the conversion with and without the bias tracker, and the rest test."""
    tracker = BiasTracker(limits=still)  # a throwaway one: no samples go in
    raw_payload, payload = codec.encode(messages.Kind.RAW, messages.empty(messages.Kind.RAW, 0)), \
        codec.new_payload(messages.Kind.CALIBRATED, 0)
    conversion.fill(codec.records(raw_payload), codec.records(payload))
    conversion.fill_and_track(raw_payload, payload, 0, tracker, SeqWatch().state)  # nothing is left to do
    assess(np.arange(2.0), np.ones((2, 3)), np.zeros((2, 2)), still)
    rows = np.column_stack([np.arange(2.0), np.ones((2, 3)), np.zeros((2, 2))])
    assess(rows[:, 0], rows[:, 1:4], rows[:, 4:], still)  # a row buffer's columns, as the bias tracker passes them


def _reply_json(query: zenoh.Query, key: str, body: dict) -> None:
    query.reply(key, json.dumps(body), encoding=zenoh.Encoding.APPLICATION_JSON)


def run(args: argparse.Namespace, profile: Profile, still: StillLimits, calibration: Calibration | None = None,
        save_dir: Path | None = None, bias: BiasParams | None = BiasParams()) -> int:
    """Run the live service until SIGINT/SIGTERM or --duration; returns the exit code."""
    with Service("calibrate", args) as svc:
        cal = LiveCalibration(svc, profile, still, calibration, measure=not args.skip_zero_rate,
                              save_dir=save_dir, bias=bias, timeout_s=args.zero_rate_timeout)
        pub = svc.session.declare_publisher(keys.calibrated(svc.device),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        cal_key, zero_key = keys.calibration(svc.device), keys.calibration_zero_rate(svc.device)

        started = closed = False
        busy = threading.Lock()  # held while a sample is handled: shutdown waits for it

        def on_raw(sample: zenoh.Sample) -> None:
            with busy:
                if not closed:
                    handle(sample)

        def handle(sample: zenoh.Sample) -> None:
            nonlocal started
            try:
                raw = codec.payload_of(sample)
                n_in = codec.check(raw, messages.Kind.RAW)
            except codec.CodecError as e:
                svc.drop("decode", str(e))
                return
            sent = False
            try:
                payload, n = cal.process(raw, n_in)
                if n:
                    if not started:
                        codec.records(payload)["flags"][0] |= messages.RESTART  # this stream begins here
                        started = True
                    pub.put(payload)
                    svc.observe_latency(codec.t_host_ns(payload), (("samples_in", n_in), ("samples_out", n)))
                    sent = True
                    cal.finish()
            except Exception as e:  # keep serving; the failure is counted and logged
                svc.drop("internal", f"{type(e).__name__}: {e}", n_in)
            finally:
                if not sent:  # counted with the latency otherwise
                    svc.count("samples_in", n_in)

        def on_calibration(query: zenoh.Query) -> None:
            svc.count("queries_calibration")
            _reply_json(query, cal_key, cal.calibration_reply())

        def on_zero_rate(query: zenoh.Query) -> None:
            svc.count("queries_zero_rate")
            # Only a query for exactly this key starts a measurement: a wildcard one (imu/**) just reads.
            _reply_json(query, zero_key, cal.request_zero_rate(start=str(query.key_expr) == zero_key))

        sub = svc.session.declare_subscriber(keys.raw(svc.device), on_raw)
        queryables = [svc.session.declare_queryable(cal_key, on_calibration),
                      svc.session.declare_queryable(zero_key, on_zero_rate)]
        svc.log.info("calibrating %s -> %s with profile %s; queryables %s and %s; new calibrations are "
                     "saved in %s", keys.raw(svc.device), keys.calibrated(svc.device), profile.name, cal_key,
                     zero_key, (save_dir or default_dir()).resolve())
        svc.wait()
        for q in queryables:
            q.undeclare()
        sub.undeclare()
        with busy:  # samples still queued for the callback are not published on an undeclared publisher
            closed = True
        pub.undeclare()
    return 0
