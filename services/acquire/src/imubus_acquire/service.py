"""The acquire service: a source's samples onto imu/<device>/raw.

sim: the simulated board, paced on an absolute schedule. serial: a real device on a serial
port, one batch per read, so batching follows the device's bursts. replay: a recording (or a
ROS 2 bag) back onto the live keys (replay.py).
"""

import argparse
import math
import threading
import time

import zenoh

from imubus_contract import codec, keys, stopping
from imubus_contract.messages import RESTART, Kind
from imubus_contract.service import Service, make_parser, positive_float, setup_logging

from .board import BoardParams, misalignment_matrix
from .formats import DECODER_NAMES
from .formats.csv_counts import DEFAULT_COLUMNS
from .motion import SCRIPTS
from .pacing import Schedule
from .record import record_csv
from .replay import publish_replay
from .replay_input import STREAMS, ReplayInput, open_input
from .serial_source import PortConfigError, SerialSource
from .sim import DEFAULT_RATE_HZ, Simulator

SOURCES = ("sim", "serial", "replay")
MAX = "max"  # --speed max: a replay as fast as its consumers take it
_DETAIL_EVERY_S = 0.1  # the serial source's status detail is refreshed this often
_WARN_EVERY_S = 5.0  # falling behind is logged at most this often
_BOARD = BoardParams()


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text!r}")
    return value


def speed_factor(text: str) -> float:
    """An argparse type: a positive factor, or 'max' (math.inf; 'inf' too, as a parsed max prints itself)."""
    if text.strip().lower() in (MAX, "inf"):
        return math.inf
    try:
        return positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive factor such as 0.5, 1 or 10, or {MAX}, "
                                         f"got {text!r}") from None


def _volt_pair(text: str) -> tuple[float, float]:
    try:
        xz, yz = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two voltages XZ,YZ such as 1.245,1.218, got {text!r}") from None
    for v in (xz, yz):
        if not math.isfinite(v) or not 0 <= v <= _BOARD.vref_v:
            raise argparse.ArgumentTypeError(f"a zero-rate voltage must lie in 0..{_BOARD.vref_v} V, got {v}")
    return xz, yz


def _triple(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three numbers X,Y,Z such as 0.03,-0.02,0.05, got {text!r}")
    return values


def _scales(text: str) -> tuple[float, float, float]:
    values = _triple(text)
    if not all(0.5 <= v <= 2.0 for v in values):
        raise argparse.ArgumentTypeError(f"a scale factor must lie in 0.5..2, got {text!r}")
    return values


def _angle(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or not 0 <= value <= 45:
        raise argparse.ArgumentTypeError(f"a misalignment must lie in 0..45 degrees, got {text!r}")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _signs(text: str) -> tuple[int, int]:
    try:
        xz, yz = (int(v) for v in text.split(","))
    except ValueError:
        xz = yz = 0
    if xz not in (-1, 1) or yz not in (-1, 1):
        raise argparse.ArgumentTypeError(f"expected two signs XZ,YZ, each 1 or -1, such as 1,-1, got {text!r}")
    return xz, yz


def build_parser() -> argparse.ArgumentParser:
    """The imubus-acquire command line."""
    p = make_parser("acquire", "Acquire IMU samples and publish them as RAW ADC counts on imu/<device>/raw; "
                               "the simulator also publishes its ground truth on imu/<device>/truth.")
    p.add_argument("--source", choices=SOURCES, default="sim",
                   help="where samples come from; sim: a simulated Acc_Gyro board (LIS331AL + LPR550AL, "
                        "10-bit ADC) moving through a scripted 60 s motion that repeats; serial: a device on "
                        "--port (no truth is published); replay: the recording or ROS 2 bag --input")
    p.add_argument("--batch", type=_positive_int, default=1, metavar="N",
                   help="samples per published message (sim, and replay of a ROS 2 bag; the serial source "
                        "publishes one message per read, a replayed recording its recorded messages)")
    p.add_argument("--speed", type=speed_factor, default=1.0, metavar="FACTOR",
                   help="sim: run simulated time FACTOR times faster than the wall clock; replay: FACTOR times "
                        "the recorded timing (0.5, 1, 10, ...), or max: as fast as the consumers take it, "
                        "with no loss")
    p.add_argument("--wait-subscriber", type=float, default=5.0, metavar="SECONDS",
                   help="hold the first sample until a subscriber to the raw key appears, at most this long")
    p.add_argument("--record-csv", metavar="FILE",
                   help="offline: write --duration seconds of samples to FILE as fast as possible, without "
                        "Zenoh; columns t,AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ,qw,qx,qy,qz (t in s from 0, "
                        "the truth quaternion w,x,y,z sensor to earth)")
    ser = p.add_argument_group("serial source")
    ser.add_argument("--port", metavar="PORT",
                     help="serial device or pyserial URL, e.g. /dev/ttyUSB0, /dev/serial/by-id/..., "
                          "socket://HOST:PORT, rfc2217://HOST:PORT; waited for if it is not there yet, and "
                          "reopened after an unplug")
    ser.add_argument("--baud", type=_positive_int, default=115200, help="baud rate")
    ser.add_argument("--format", choices=DECODER_NAMES, default="auto",
                     help="wire format: acc_gyro (AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ[,t_us] lines), csv "
                          "(integer lines, see --columns), frame (binary, docs/serial-protocol.md), mavlink "
                          "(RAW_IMU, SCALED_IMU, HIGHRES_IMU); auto: recognise it from the first bytes and "
                          "report the choice and why in the status")
    ser.add_argument("--columns", metavar="MAP",
                     help=f"csv column map, a comma list of ax,ay,az,gx,gy,gz,t_us,seq,skip; ax..gz go to "
                          f"counts slots 0..5; without it: {DEFAULT_COLUMNS}")
    ser.add_argument("--nominal-rate", type=positive_float, metavar="HZ",
                     help="the device's sample rate, if known; without it the rate is estimated from the data")
    sim = p.add_argument_group("sim source")
    sim.add_argument("--rate", type=positive_float, default=DEFAULT_RATE_HZ, metavar="HZ", help="simulator sample rate")
    sim.add_argument("--seed", type=int, default=0, help="seed of the motion's variations and of the sensor noise")
    sim.add_argument("--zero-rate-volts", type=_volt_pair, metavar="XZ,YZ",
                     default=",".join(str(v) for v in _BOARD.gyro_zero_rate_v),
                     help="true zero-rate output of the gyro's XZ and YZ channels, V (the datasheet says 1.23)")
    sim.add_argument("--acc-noise", type=_non_negative_float, default=_BOARD.acc_noise_g, metavar="G",
                     help="accelerometer noise, g rms per axis")
    sim.add_argument("--gyro-noise", type=_non_negative_float, default=_BOARD.gyro_noise_dps, metavar="DPS",
                     help="gyro noise, deg/s rms per channel")
    sim.add_argument("--motion", choices=SCRIPTS, default="default",
                     help="motion script; default: the 60 s tour of rotations and shaking; six-faces: each "
                          "face down in turn, held 5 s (for accel-6pos); axis-map: swings about Y, then "
                          "about X, between level rests (for axis-map)")
    sim.add_argument("--acc-offset", type=_triple, metavar="X,Y,Z",
                     default=",".join(f"{v:g}" for v in _BOARD.acc_offset_g),
                     help="accelerometer offset per axis, g (added to the reading); a list that starts with "
                          "a minus needs the = form, e.g. --acc-offset=-0.02,0,0.05")
    sim.add_argument("--acc-scale", type=_scales, metavar="X,Y,Z",
                     default=",".join(f"{v:g}" for v in _BOARD.acc_scale),
                     help="accelerometer scale factor per axis (the reading is scale·(misalignment·true) + offset)")
    sim.add_argument("--acc-misalignment", type=_angle, default=0.0, metavar="DEG",
                     help="accelerometer axes rotated by DEG degrees about a fixed axis chosen by --seed")
    sim.add_argument("--gyro-drift", type=_finite, default=_BOARD.gyro_drift_dps_per_min, metavar="DPS_PER_MIN",
                     help="gyro zero-rate drift: both channels' zero moves by this many deg/s per minute of "
                          "simulated time, from the true zero at t = 0")
    sim.add_argument("--gyro-swap", action="store_true",
                     help="wire the XZ gyro channel to ADC input 4 and the YZ channel to input 3 (counts "
                          "slots 4 and 3), the opposite of the datasheet board")
    sim.add_argument("--gyro-invert", type=_signs, metavar="XZ,YZ",
                     default=",".join(str(v) for v in _BOARD.gyro_channel_invert),
                     help="extra sign of the XZ and YZ gyro channels, e.g. 1,-1 for a channel mounted flipped "
                          "(--gyro-invert=-1,1 when the list starts with a minus)")
    rep = p.add_argument_group("replay source (docs/replay.md)")
    rep.add_argument("--input", metavar="FILE",
                     help="an imubus recording (MCAP), or a ROS 2 bag in MCAP (a file, or the directory "
                          "ros2 bag record writes) whose sensor_msgs/msg/Imu topic is replayed as calibrated samples")
    rep.add_argument("--streams", choices=STREAMS, default="auto",
                     help="what to replay: raw (through calibrate and fuse, as on hardware), calibrated (into "
                          "fuse only, for fusion-only comparisons); auto: raw when recorded, else calibrated")
    rep.add_argument("--topic", metavar="TOPIC",
                     help="the sensor_msgs/msg/Imu topic of a ROS 2 bag, e.g. /imu/data (default: its only one)")
    rep.add_argument("--loop", action="store_true", help="start again from --start at the end, flagged RESTART")
    rep.add_argument("--start", type=_non_negative_float, default=0.0, metavar="S",
                     help="begin S seconds into the recording (recorded time after its first sample)")
    rep.add_argument("--end", type=positive_float, metavar="S",
                     help="stop S seconds into the recording (default: at its end)")
    rep.add_argument("--window", type=_positive_int, default=64, metavar="N",
                     help="flow control: at most N published messages not yet through every consumer (fuse "
                          "and calibrate); keep it below fuse's --queue-batches")
    rep.add_argument("--consumer-timeout", type=positive_float, default=30.0, metavar="SECONDS",
                     help="flow control: a consumer that makes no progress for this long is not waited for any "
                          "more, until it publishes again")
    return p


def make_simulator(args: argparse.Namespace) -> Simulator:
    """The simulator the parsed options describe."""
    matrix = misalignment_matrix(args.acc_misalignment, args.seed) if args.acc_misalignment else _BOARD.acc_matrix
    params = BoardParams(gyro_zero_rate_v=args.zero_rate_volts, acc_noise_g=args.acc_noise,
                         gyro_noise_dps=args.gyro_noise, acc_offset_g=args.acc_offset, acc_scale=args.acc_scale,
                         acc_matrix=matrix, gyro_drift_dps_per_min=args.gyro_drift, gyro_swap=args.gyro_swap,
                         gyro_channel_invert=args.gyro_invert)
    return Simulator(args.rate, args.seed, params, motion=args.motion)


def _await_subscriber(svc: Service, pub: zenoh.Publisher, timeout_s: float) -> None:
    """Hold the first sample until someone subscribes (up to timeout_s), so a pipeline starts complete."""
    deadline = time.monotonic() + timeout_s
    if not pub.matching_status.matching:
        svc.log.info("waiting up to %g s for a subscriber on %s", timeout_s, pub.key_expr)
    while not pub.matching_status.matching and time.monotonic() < deadline:
        if svc.stop_event.wait(0.01):
            return
    if not pub.matching_status.matching:
        svc.log.info("no subscriber on %s yet; publishing anyway", pub.key_expr)


def publish_sim(svc: Service, sim: Simulator, batch: int, speed: float = 1.0) -> None:
    """Publish the simulator's batches on an absolute schedule until stopped or --duration has elapsed."""
    # Blocking congestion control: a slow link delays samples rather than dropping them.
    options = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    raw_pub = svc.session.declare_publisher(keys.raw(svc.device), **options)
    truth_pub = svc.session.declare_publisher(keys.truth(svc.device), **options)
    schedule = Schedule(batch / (sim.rate_hz * speed), time.monotonic())
    computed = threading.Event()  # set: the thread computing the samples ahead ends
    sim.compute_ahead(computed)
    # Built when a status is published: updated for every batch of one sample, it cost more than the sample.
    svc.detail = lambda: {"source": "sim", "motion": sim.motion.script, "rate_hz": sim.rate_hz, "speed": speed,
                          "batch": batch, "samples_published": svc.counters["samples_published"],
                          "behind_schedule": schedule.behind_episodes,
                          "max_late_ms": round(schedule.max_late_s * 1e3, 3)}
    svc.ready()
    _await_subscriber(svc, raw_pub, svc.args.wait_subscriber)
    schedule.start = time.monotonic()
    end = math.inf if svc.args.duration is None else schedule.start + svc.args.duration
    last_warning = -math.inf
    first = True
    try:
        while schedule.due <= end:
            now = time.monotonic()
            if now > end or svc.stop_event.wait(max(schedule.due - now, 0.0)):
                break
            now = time.monotonic()
            # Behind: the loop publishes at once, without waiting, until the schedule is met again.
            if schedule.tick(now):
                svc.count("behind_schedule")
                if now - last_warning >= _WARN_EVERY_S:
                    last_warning = now
                    svc.log.warning("%.1f ms behind schedule (%d times so far); catching up",
                                    schedule.late_s * 1e3, schedule.behind_episodes)
            raw, truth = sim.next_payloads(batch, time.time_ns())
            if first:  # the stream begins: downstream can tell a restart from a loss
                for payload in (raw, truth):
                    codec.records(payload)["flags"][0] |= RESTART
                first = False
            raw_pub.put(raw)
            truth_pub.put(truth)
            svc.count("samples_published", batch)
            sim.idle()
    finally:
        computed.set()
        raw_pub.undeclare()
        truth_pub.undeclare()


def publish_serial(svc: Service, source: SerialSource) -> None:
    """Publish one RAW batch per read of the port until stopped or --duration has elapsed."""
    options = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    raw_pub = svc.session.declare_publisher(keys.raw(svc.device), **options)
    svc.detail = source.detail()
    svc.ready()
    # A device cannot be paused: open the port only once someone listens, so the first samples count.
    _await_subscriber(svc, raw_pub, svc.args.wait_subscriber)
    end = math.inf if svc.args.duration is None else time.monotonic() + svc.args.duration
    reported = source.counters()
    for name, value in reported.items():
        svc.count(name, value)  # every counter shows from the first report, zeros too
    next_detail = 0.0
    first = True
    try:
        while not svc.stop_event.is_set():
            now = time.monotonic()
            if now >= end:
                break
            batch = source.read(svc.stop_event)
            if batch is not None and len(batch):
                if first:
                    batch["flags"][0] |= RESTART  # the stream begins: downstream can tell a restart from a loss
                    first = False
                for payload in codec.encode_split(Kind.RAW, batch):  # a big burst: several payloads
                    raw_pub.put(payload)
            for name, value in source.counters().items():
                if value != reported.get(name, 0):
                    svc.count(name, value - reported.get(name, 0))
                    reported[name] = value
            if now >= next_detail:
                next_detail = now + _DETAIL_EVERY_S
                svc.detail = source.detail()
    finally:
        svc.detail = source.detail()
        source.close()
        raw_pub.undeclare()


def configure(args: argparse.Namespace) -> SerialSource | Simulator | ReplayInput:
    """The source the options describe (a serial port is not opened yet); ValueError if they do not go together."""
    if args.source != "replay":
        given = [flag for flag, value in (("--input", args.input), ("--topic", args.topic), ("--loop", args.loop),
                                          ("--start", args.start), ("--end", args.end)) if value]
        if given:
            raise ValueError(f"{', '.join(given)} go with --source replay")
        if math.isinf(args.speed):
            raise ValueError(f"--speed {MAX} goes with --source replay")
    if args.source == "replay":
        if args.input is None:
            raise ValueError("--source replay needs --input FILE (an imubus recording or a ROS 2 bag in MCAP)")
        if args.record_csv is not None:
            raise ValueError("--record-csv records the simulator; it does not go with --source replay")
        if args.end is not None and args.end <= args.start:
            raise ValueError(f"--end {args.end:g} must come after --start {args.start:g}")
        return open_input(args.input, args.streams, args.device, args.topic, args.batch)
    if args.source == "serial":
        if args.port is None:
            raise ValueError("--source serial needs --port PORT")
        if args.record_csv is not None:
            raise ValueError("--record-csv records the simulator; it does not go with --source serial")
        return SerialSource.open(args.port, args.baud, args.format, args.columns, args.nominal_rate,
                                 setup_logging("acquire", args.log_level))
    if args.record_csv is not None and args.duration is None:
        raise ValueError("--record-csv needs --duration SECONDS (of simulated time)")
    return make_simulator(args)


def main(argv: list[str] | None = None) -> int:
    """Run imubus-acquire; return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        source = configure(args)
    except ValueError as e:
        return parser.fail(str(e))
    log = setup_logging("acquire", args.log_level)
    if args.record_csv is not None:
        stopping.release()  # offline: Ctrl-C interrupts
        try:
            rows = record_csv(source, args.record_csv, args.duration)
        except (OSError, ValueError) as e:
            log.error("cannot record %s: %s", args.record_csv, e)
            return 1
        log.info("wrote %d samples (%.3f s at %g Hz) to %s", rows, rows / args.rate, args.rate, args.record_csv)
        return 0
    try:
        with Service("acquire", args) as svc:
            if isinstance(source, ReplayInput):
                publish_replay(svc, source, args, _await_subscriber)
            elif isinstance(source, SerialSource):
                publish_serial(svc, source)
            else:
                publish_sim(svc, source, args.batch, args.speed)
    except (zenoh.ZError, PortConfigError, ValueError) as e:
        log.error("%s", e)
        return 1
    return 0
