"""Guided calibrations in the terminal: `imubus-calibrate accel-6pos` and `imubus-calibrate axis-map`.

Raw samples come from imu/<device>/raw (or a CSV of counts), are converted with the profile's
datasheet values, cut into stillness windows and handed to the pure parts (six_position,
axis_map); this module only prompts, shows progress, prints the results and saves the file.
"""

import argparse
import queue
import sys
import threading
import time

import numpy as np
import zenoh

from imubus_contract import codec, keys
from imubus_contract.codec import CodecError
from imubus_contract.csvio import CsvError
from imubus_contract.messages import Kind
from imubus_contract.service import make_parser, positive_float
from imubus_contract.session import open_session

from . import axis_map, six_position
from .calibration import Calibration
from .convert import Conversion
from .offline import read_raw
from .profiles import Profile, add_profile_arguments, profile_from_args
from .options import add_still_arguments, still_limits
from .stillness import StillLimits, WindowSplitter

WIZARDS = ("accel-6pos", "axis-map")
_CSV_CHUNK = 50  # samples per step when reading a file
_POLL_S = 0.1  # longest wait for samples before checking the deadline again
# The wizards read the accelerometer through the datasheet values, which accel-6pos is there to
# correct: before it, a face may read well beyond 1 g ± 0.1, so |acc| is judged more loosely.
WIZARD_LIMITS = StillLimits(acc_norm_tol_g=0.3)

DESCRIPTIONS = {
    "accel-6pos": (
        "Six-position accelerometer calibration: hold the device still on each of its six faces in turn; "
        "a least-squares fit gives the offset, scale and cross-axis misalignment of the accelerometer "
        "(corrected_g = matrix @ (reading_g - offset_g)). Prints the residual of every position, refuses "
        "a clearly wrong fit (exit 1) and saves a calibration file (methods [\"accel-6pos\"])."),
    "axis-map": (
        "Gyro axis mapping, the seed's procedure: hold the device level and still, turn it about Y "
        "(tilt the X axis up and down) a few times, then about X; finds which gyro slot measures each "
        "turn and its sign from the accelerometer's angle rates d(Axz)/dt and d(Ayz)/dt. Refuses an "
        "ambiguous result (exit 1) and saves a calibration file with [axis_map] (methods [\"axis-map\"])."),
}


class Refused(Exception):
    """The calibration cannot be completed; the message says why."""


def build_parser(name: str) -> argparse.ArgumentParser:
    """The command line of one wizard."""
    p = make_parser("calibrate", DESCRIPTIONS[name])
    p.prog = f"imubus-calibrate {name}"
    for action in p._actions:
        # Shared service options with no meaning here; --duration still caps the run like --timeout.
        if action.dest in ("status_period", "duration"):
            action.help = argparse.SUPPRESS
    add_profile_arguments(p)
    p.add_argument("--output", metavar="FILE",
                   help="where to save the calibration (default: <device>-<id>.toml in $IMUBUS_CALIBRATION_DIR, "
                        "else ~/.local/share/imubus/calibrations)")
    p.add_argument("--input", metavar="RAW.csv",
                   help="read raw counts from a CSV (columns t and the profile's channels, e.g. the simulator's "
                        "--record-csv output) instead of imu/<device>/raw; implies --non-interactive")
    p.add_argument("--non-interactive", action="store_true",
                   help="do not wait for Enter: take each step as the data shows it (e.g. driven by the "
                        "simulator's --motion six-faces or axis-map)")
    hold = 3.0 if name == "accel-6pos" else 2.0
    p.add_argument("--hold", type=positive_float, default=hold, metavar="S",
                   help="seconds of stillness to average per position" if name == "accel-6pos"
                   else "seconds of level stillness before the turns")
    p.add_argument("--timeout", type=positive_float, default=300.0, metavar="S",
                   help="give up after this many seconds (wall clock), saying what was still missing")
    s = p.add_argument_group("stillness", "a window of sensor time is at rest when the gyro and the accelerometer "
                             "vary little and the accelerometer's direction does not turn (docs/calibration.md)")
    add_still_arguments(s, WIZARD_LIMITS, "length of one stillness window, seconds of sensor time", "--window")
    return p


# -- terminal ----------------------------------------------------------------------------------------
class Terminal:
    """Prompts and results on stdout; a progress line updated in place on a TTY, one line per step otherwise."""

    def __init__(self, out=None):
        self.out = out or sys.stdout
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._shown = ""  # the progress text on screen (TTY) or last printed (not a TTY)
        self._open = False  # a TTY progress line awaits its newline

    def say(self, text: str = "") -> None:
        """A line of its own (ends any progress line first)."""
        self._close()
        print(text, file=self.out, flush=True)

    def progress(self, text: str) -> None:
        """Show the progress of the current step."""
        if self.tty:
            pad = max(len(self._shown) - len(text), 0)
            self.out.write("\r" + text + " " * pad)
            self.out.flush()
            self._open = True
        elif text != self._shown:
            print(text, file=self.out, flush=True)
        self._shown = text

    def _close(self) -> None:
        if self._open:
            self.out.write("\n")
            self._open = False
        self._shown = ""


def _bar(done: float, total: float, width: int = 20) -> str:
    k = int(round(width * min(done / total, 1.0))) if total > 0 else width
    return "[" + "#" * k + "." * (width - k) + "]"


class Keyboard:
    """Lines typed on stdin, read by a thread so that waiting for Enter respects the deadline."""

    def __init__(self, stream=None):
        self._lines: queue.Queue = queue.Queue()
        stream = stream or sys.stdin
        threading.Thread(target=self._read, args=(stream,), daemon=True, name="keyboard").start()

    def _read(self, stream) -> None:
        for line in stream:
            self._lines.put(line)
        self._lines.put(None)

    def wait_enter(self, deadline: "Deadline") -> None:
        """Block until Enter; Refused on the deadline or when stdin closes."""
        try:
            line = self._lines.get(timeout=max(deadline.left(), 0.0))
        except queue.Empty:
            raise Refused("timed out waiting for Enter") from None
        if line is None:
            raise Refused("stdin closed while waiting for Enter (use --non-interactive when no one is typing)")


class Deadline:
    """The wall-clock limit of the whole run."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()

    @property
    def expired(self) -> bool:
        return self.left() <= 0


# -- sources of raw samples --------------------------------------------------------------------------
class BusSource:
    """RAW batches from imu/<device>/raw."""

    def __init__(self, args: argparse.Namespace):
        self.key = keys.raw(args.device)
        self.where = self.key
        self.received = 0
        self.undecodable = 0
        self.ended = False
        self._batches: queue.Queue = queue.Queue()
        self.session = open_session(args)
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            kind, batch = codec.decode(codec.payload_of(sample))
        except CodecError:
            self.undecodable += 1
            return
        if kind != Kind.RAW or len(batch) == 0:
            self.undecodable += 1
            return
        self._batches.put(batch)

    def read(self, timeout: float):
        """(t s (n,), counts (n, 6)) of the next batch, or None if none arrived within timeout."""
        try:
            batch = self._batches.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None
        self.received += len(batch)
        return batch["t_sensor_ns"] / 1e9, batch["counts"]

    def flush(self) -> None:
        """Drop what arrived so far (samples from before the user was ready)."""
        while True:
            try:
                self._batches.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


class CsvSource:
    """Samples of a CSV of raw counts, a few at a time, as fast as they are read."""

    def __init__(self, path: str, profile: Profile):
        self.where = path
        self._t, self._counts = read_raw(path, profile)
        self._next = 0
        self.received = 0

    @property
    def ended(self) -> bool:
        return self._next >= len(self._t)

    def read(self, timeout: float):
        if self.ended:
            return None
        i, j = self._next, min(self._next + _CSV_CHUNK, len(self._t))
        self._next = j
        self.received += j - i
        return self._t[i:j], self._counts[i:j]

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


# -- shared stepping ---------------------------------------------------------------------------------
class Stream:
    """Windows of converted samples from a source, within the run's deadline."""

    def __init__(self, source, profile: Profile, limits: StillLimits, deadline: Deadline):
        self.source, self.profile, self.deadline = source, profile, deadline
        self.conversion = Conversion(profile)
        self.splitter = WindowSplitter(limits, names=gyro_names(profile))
        self._zero = np.array(profile.gyro_zero)
        self._per_dps = np.array(profile.gyro_per_dps)

    def slot_rates(self, counts) -> np.ndarray:
        """Rate of each gyro slot (profile.gyro_slots order), deg/s, datasheet zero, not inverted."""
        return (self.conversion.gyro_raw(counts) - self._zero) / self._per_dps

    def windows(self, missing: str):
        """The next closed windows (possibly none); Refused when the input ends or time runs out."""
        got = self.source.read(min(_POLL_S, max(self.deadline.left(), 0.0)))
        if got is None:
            if self.source.ended:
                raise Refused(f"the input {self.source.where} ended with {missing}")
            if self.deadline.expired:
                none = "" if self.source.received else f" (no raw samples arrived on {self.source.where})"
                raise Refused(f"timed out after {self.deadline.seconds:g} s with {missing}{none}")
            return []
        t, counts = got
        return self.splitter.feed(t, self.conversion.acc_g(counts), self.slot_rates(counts))

    def restart(self) -> None:
        """Drop queued samples and the window being filled (after the user was asked to act)."""
        self.source.flush()
        self.splitter.reset()


def gyro_names(profile: Profile) -> list[str]:
    """Name of each gyro slot (profile.gyro_slots order): its channel name, else 'slot N'."""
    return [profile.channels[s] or f"slot {s}" for s in profile.gyro_slots]


def _fmt(v) -> str:
    return " ".join(f"{x:+.4f}" for x in v)


# -- accel-6pos --------------------------------------------------------------------------------------
def run_accel_6pos(args, profile: Profile, stream: Stream, term: Terminal, keyboard: Keyboard | None) -> int:
    collector = six_position.FaceCollector(args.hold, max_turn_deg=stream.splitter.limits.max_turn_deg)
    total = len(six_position.FACES)
    term.say(f"Six-position accelerometer calibration of {args.device} (profile {profile.name}), "
             f"reading {stream.source.where}.")
    if keyboard is None:
        term.say(f"Waiting for the six faces, each held still for {args.hold:g} s, in any order: "
                 + ", ".join(str(f) for f in six_position.FACES) + ".")
    prompted = None
    while collector.missing:
        if keyboard is not None and prompted is None:
            prompted = collector.missing[0]
            k = total - len(collector.missing) + 1
            term.say(f"[{k}/{total}] {prompted.instruction}, then press Enter and hold it still for "
                     f"{args.hold:g} s.")
            keyboard.wait_enter(stream.deadline)
            stream.restart()
            collector.reset()
        missing = "face(s) still missing: " + ", ".join(str(f) for f in collector.missing)
        for window in stream.windows(missing):
            for event in collector.feed(window):
                done = {p.face for p in collector.collected}
                if isinstance(event, six_position.Progress) and event.face in done:
                    term.progress(f"  still on {event.face.name}, already collected: turn the device onto "
                                  f"{'another face' if prompted is None else prompted.name}")
                elif isinstance(event, six_position.Progress):
                    term.progress(f"  {event.face.name}: holding still {_bar(event.held_s, event.hold_s)} "
                                  f"{event.held_s:.1f}/{event.hold_s:g} s")
                elif isinstance(event, six_position.Moved):
                    if event.face not in done:
                        term.say(f"  moved after {event.held_s:.1f} s ({event.reason}): hold still; "
                                 f"this position starts again")
                elif isinstance(event, six_position.NotAFace):
                    face, off = six_position.face_of(event.direction, 90.0)
                    term.say(f"  still, but no axis is vertical (nearest {face.name}, {off:.0f}° off): "
                             f"lay the device flat on a face")
                elif isinstance(event, six_position.Collected):
                    p = event.position
                    if event.repeat:
                        earlier = next(i for i, q in enumerate(collector.collected) if q.face == p.face)
                        if earlier == len(collector.collected) - 1:
                            continue  # not moved yet since it was collected (the progress line says so)
                        raise Refused(f"face {p.face} was held again after other faces (it is position "
                                      f"{earlier + 1}): each face must be held once; start again")
                    note = "" if prompted in (None, p.face) else f" (asked for {prompted.name})"
                    term.say(f"  collected position {len(collector.collected)}/{total}: {p.face}{note}, "
                             f"mean {_fmt(p.mean_g)} g over {p.n} samples")
                    prompted = None
            if keyboard is not None and prompted is None:
                break  # the rest of this batch predates the next prompt

    result = six_position.fit(collector.collected)
    term.say()
    term.say("position  face        mean reading (g)             samples  residual (g)")
    for i, (p, r) in enumerate(zip(result.positions, result.residual_g)):
        term.say(f"{i + 1:>8}  {p.face.name:<10}  {_fmt(p.mean_g)}  {p.n:>7}  {r:.4f}")
    term.say(f"offset (g):       {_fmt(result.offset_g)}")
    for i, row in enumerate(result.matrix):
        term.say(f"{'matrix:' if i == 0 else '':<18}{_fmt(row)}")
    term.say(f"scale:            {_fmt(result.scale)}")
    term.say("misalignment (°): " + " ".join(f"{m:.3f}" for m in result.misalignment_deg)
             + f" (common rotation {result.rotation_deg:.3f}°)")
    problems = result.problems()
    if problems:
        raise Refused("the fit is refused: " + "; ".join(problems))
    cal = Calibration.new(board=profile.name, device=args.device, methods=["accel-6pos"],
                          accel_offset_g=result.offset_g.tolist(), accel_matrix=result.matrix.tolist(),
                          residual_g=result.residual_g.tolist())
    path = cal.save(args.output)
    term.say(f"saved calibration {cal.id} to {path}")
    return 0


# -- axis-map ----------------------------------------------------------------------------------------
_MIN_TURN_S = 2.0  # a turn lasts at least this long: a pause at the end of one swing does not end it


def _level_step(args, stream: Stream, term: Terminal, keyboard: Keyboard | None) -> None:
    """Wait until the device has been level (+Z up) and still for args.hold seconds."""
    level = six_position.Face(2, 1)
    term.say(f"Hold the device level (+Z up) and still for {args.hold:g} s"
             + (", then press Enter." if keyboard is not None else "."))
    if keyboard is not None:
        keyboard.wait_enter(stream.deadline)
        stream.restart()
    collector = six_position.FaceCollector(args.hold, max_turn_deg=stream.splitter.limits.max_turn_deg)
    while True:
        for window in stream.windows("the level rest still missing"):
            for event in collector.feed(window):
                if isinstance(event, six_position.Progress):
                    term.progress(f"  level: holding still {_bar(event.held_s, event.hold_s)} "
                                  f"{event.held_s:.1f}/{event.hold_s:g} s")
                elif isinstance(event, six_position.Moved):
                    term.say(f"  moved after {event.held_s:.1f} s ({event.reason}): hold still")
                elif isinstance(event, six_position.NotAFace):
                    term.say(f"  still, but tilted {event.off_deg:.0f}° from the nearest face: set it level, +Z up")
                elif isinstance(event, six_position.Collected):
                    if event.position.face == level:
                        term.say(f"  level and still: mean {_fmt(event.position.mean_g)} g")
                        return
                    term.say(f"  still with {event.position.face.name}, not level: turn it so +Z points up")
                    collector.collected.clear()


def _turn_step(about: str | None, stream: Stream, term: Terminal) -> axis_map.Detection:
    """Samples from the first moving window to the next still one (after _MIN_TURN_S), analysed.

    about None: the turn the accelerometer shows most (non-interactive, turns as they come).
    """
    windows, turning_s = [], 0.0
    what = "the turns about Y and X" if about is None else f"the turn about {about.upper()}"
    while True:
        for window in stream.windows(f"{what} still missing"):
            if not windows and window.still:
                continue  # not started yet
            if window.still and turning_s >= _MIN_TURN_S:
                t = np.concatenate([w.t for w in windows])
                acc = np.concatenate([w.acc_g for w in windows])
                gyro = np.concatenate([w.gyro_dps for w in windows])
                if about is None:
                    about = max("yx", key=lambda a: axis_map.turn_range_deg(t, acc, a))
                return axis_map.detect(t, acc, gyro, stream.profile.gyro_slots, about)
            windows.append(window)
            turning_s += window.duration_s
            term.progress(f"  turning: {turning_s:.0f} s, then hold still")


def _describe(d: axis_map.Detection, profile: Profile) -> str:
    name = dict(zip(profile.gyro_slots, gyro_names(profile)))
    top = d.variance[0] if d.variance[0] > 0 else 1.0
    others = ", ".join(f"slot {s} {v / top:.3f}" for s, v in zip(d.slots[1:], d.variance[1:])) or "none"
    return (f"about {d.about.upper()}: slot {d.slot} ({name.get(d.slot, '?')}) moved (variance relative to it: "
            f"{others}); correlation {d.correlation:+.3f} with d({d.angle})/dt, gain {d.gain:.3f}, "
            f"{d.angle} swing {d.swing_deg:.0f}°")


def run_axis_map(args, profile: Profile, stream: Stream, term: Terminal, keyboard: Keyboard | None) -> int:
    term.say(f"Gyro axis mapping of {args.device} (profile {profile.name}, {profile.gyro_kind} gyro), "
             f"reading {stream.source.where}.")
    _level_step(args, stream, term, keyboard)
    found: dict[str, axis_map.Detection] = {}
    prompts = {"y": "Turn the device about Y (tilt the X axis up and down) a few times, then hold it still",
               "x": "Turn the device about X (tilt the Y axis up and down) a few times, then hold it still"}
    if keyboard is None:
        term.say("Waiting for the turns about Y and about X (in any order), each followed by a rest.")
    while len(found) < 2:
        if keyboard is not None:
            about = "y" if "y" not in found else "x"
            term.say(prompts[about] + ". Press Enter, then start.")
            keyboard.wait_enter(stream.deadline)
            stream.restart()
        else:
            about = None
        d = _turn_step(about, stream, term)
        term.say("  " + _describe(d, profile))
        if d.about in found and keyboard is None:
            term.say(f"  the turn about {d.about.upper()} is already measured; waiting for the other one")
            continue
        if d.problems:
            raise Refused(f"the turn about {d.about.upper()} is refused: " + "; ".join(d.problems))
        found[d.about] = d
    result = axis_map.combine(found["y"], found["x"], profile.gyro_kind)
    if result.problems:
        raise Refused("the axis map is refused: " + "; ".join(result.problems))
    try:
        mapped = profile.with_axis_map(result.slots, result.invert)
    except ValueError as e:
        raise Refused(f"the axis map is refused: {e}") from None
    names = dict(zip(profile.gyro_slots, gyro_names(profile)))
    roles = ("RateAxz", "RateAyz") if profile.gyro_kind == "seed_2axis" else ("body x", "body y")
    term.say("axis map: " + "; ".join(f"{role} = slot {s} ({names[s]}), invert {i:+d}"
                                      for role, s, i in zip(roles, result.slots, result.invert)))
    if profile.gyro_kind == "3axis":
        z = mapped.gyro_axes.index("+z")
        term.say(f"Z is not observable by the accelerometer (turning about Z leaves gravity unchanged): the "
                 f"profile's z mapping is kept (slot {mapped.gyro_slots[z]}, invert {mapped.gyro_invert[z]:+d})")
    cal = Calibration.new(board=profile.name, device=args.device, methods=["axis-map"],
                          axis_map=(result.slots, result.invert))
    path = cal.save(args.output)
    term.say(f"saved calibration {cal.id} to {path}")
    return 0


RUNNERS = {"accel-6pos": run_accel_6pos, "axis-map": run_axis_map}


def main(argv: list[str] | None = None) -> int:
    """Run a wizard; argv[0] names it (accel-6pos or axis-map). Exit 0 saved, 1 refused, 2 bad usage."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in WIZARDS:
        print(f"imubus-calibrate: expected one of {', '.join(WIZARDS)}", file=sys.stderr)
        return 2
    name = argv[0]
    parser = build_parser(name)
    args = parser.parse_args(argv[1:])
    try:
        profile = profile_from_args(args)
    except ValueError as e:
        parser.error(str(e))
    limits = still_limits(args)
    seconds = args.timeout if args.duration is None else min(args.timeout, args.duration)
    term = Terminal()
    try:
        source = CsvSource(args.input, profile) if args.input else BusSource(args)
    except (CsvError, ValueError) as e:
        print(f"imubus-calibrate {name}: error: {e}", file=sys.stderr)
        return 2
    except zenoh.ZError as e:
        print(f"imubus-calibrate {name}: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 1
    keyboard = None if (args.non_interactive or args.input) else Keyboard()
    try:
        return RUNNERS[name](args, profile, Stream(source, profile, limits, Deadline(seconds)), term, keyboard)
    except Refused as e:
        term.say()
        print(f"imubus-calibrate {name}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        term.say()
        print(f"imubus-calibrate {name}: interrupted; nothing saved", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"imubus-calibrate {name}: cannot save the calibration: {e}", file=sys.stderr)
        return 1
    finally:
        source.close()


if __name__ == "__main__":
    raise SystemExit(main())
