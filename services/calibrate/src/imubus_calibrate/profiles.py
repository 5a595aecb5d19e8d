"""Board profiles: the constants and wiring of a board, read from TOML data files."""

import argparse
import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

N_SLOTS = 6  # length of the RAW message's counts field
PROFILE_DIR = Path(__file__).with_name("profiles")  # the shipped profiles, <name>.toml
AXES = ("x", "y", "z")
# The seed's 2-axis gyro: channel 0 gives RateAxz = -wy, channel 1 RateAyz = +wx.
SEED_2AXIS_AXES = ("-y", "+x")
_NAME = re.compile(r"[A-Za-z0-9_.-]+\Z")  # also a calibration file's board
OPTIONS = {"acc_range_g": ("accelerometer", "range_g"), "gyro_range_dps": ("gyroscope", "range_dps")}


@dataclass(frozen=True)
class Profile:
    """One board: how raw counts become g and deg/s, per slot of the RAW message's counts.

    Raw units are volts for kind "analog" (counts * vref / (2^adc_bits - 1)) and counts for
    "digital". Gyro channel i reads rate_i = invert_i * (raw - zero_i) / per_dps_i deg/s, which
    is the body rate about gyro_axes[i] (e.g. "-y": wy = -rate_i).
    """

    name: str
    kind: str  # "analog" | "digital"
    channels: tuple[str, ...]  # name of each counts slot ('' if unused)
    acc_slots: tuple[int, int, int]  # counts slots holding x, y, z acceleration
    acc_zero: tuple[float, float, float]  # raw reading at 0 g per axis (V or counts)
    acc_per_g: tuple[float, float, float]  # raw units per g per axis (V/g or counts/g)
    gyro_kind: str  # "seed_2axis" | "3axis"
    gyro_slots: tuple[int, ...]  # counts slots of the gyro channels (seed_2axis: XZ, YZ)
    gyro_zero: tuple[float, ...]  # raw reading at zero rate per gyro channel (V or counts)
    gyro_per_dps: tuple[float, ...]  # raw units per deg/s per gyro channel
    gyro_invert: tuple[int, ...]  # +1 or -1 per gyro channel
    gyro_axes: tuple[str, ...]  # signed body axis each gyro channel measures, e.g. "+x"
    range_g: float | None = None  # full scale of the accelerometer, g (None: unknown)
    range_dps: float | None = None  # full scale of the gyro, deg/s (None: unknown)
    adc_bits: int | None = None  # analog: ADC resolution
    vref: float | None = None  # analog: ADC reference voltage, V
    end_stops: tuple[int, int] | None = None  # lowest and highest count the converter can give
    description: str = ""
    options: tuple[tuple[str, str], ...] = ()  # the options chosen, e.g. (("acc_range_g", "4"),)
    source: str = ""  # the file it was read from

    @property
    def raw_gyro_unit(self) -> str:
        """Unit of gyro_zero and of Conversion.gyro_raw: "V" (analog) or "counts" (digital)."""
        return "V" if self.kind == "analog" else "counts"

    @property
    def counts_per_raw_unit(self) -> float:
        """Counts per raw unit: (2^bits - 1) / vref for analog (counts per V), 1 for digital."""
        return self.full_scale / self.vref if self.kind == "analog" else 1.0

    @property
    def full_scale(self) -> int:
        """Analog: the largest ADC count, 2^adc_bits - 1."""
        return (1 << self.adc_bits) - 1 if self.adc_bits else 0

    @property
    def gyro_labels(self) -> tuple[str, ...]:
        """What each gyro channel measures: XZ, YZ (the seed's 2-axis gyro) or its signed body axis."""
        return ("XZ", "YZ") if self.gyro_kind == "seed_2axis" else self.gyro_axes

    def with_gyro_zero(self, values) -> "Profile":
        """A copy with new zero-rate levels, one per gyro channel in gyro_slots order (raw units)."""
        zero = _numbers(f"profile {self.name}", "gyro zero", [float(v) for v in values], len(self.gyro_slots))
        return dataclasses.replace(self, gyro_zero=zero)

    def with_axis_map(self, slots, invert) -> "Profile":
        """A copy whose gyro channels are rewired: slot k (with sign invert[k]) feeds role k.

        seed_2axis: roles are RateAxz and RateAyz, as the seed's procedure finds them. 3axis:
        roles are body x, y (and z); without a third entry the profile's z channel is kept.
        Each channel keeps the zero level and sensitivity of its slot.
        """
        where = f"profile {self.name}: axis map"
        slots = tuple(_ints(where, "slots", slots))
        invert = tuple(_ints(where, "invert", invert))
        n = len(self.gyro_slots)
        roles = n if self.gyro_kind == "seed_2axis" else 3
        if len(slots) != len(invert) or not (len(slots) == roles or (roles == 3 and len(slots) == 2)):
            raise ValueError(f"{where}: expected {roles}{' (or 2: x, y)' if roles == 3 else ''} slots and "
                             f"as many inverts, got {len(slots)} and {len(invert)}")
        if self.gyro_kind == "seed_2axis":
            axes = SEED_2AXIS_AXES
        else:
            axes = tuple("+" + a for a in AXES[:len(slots)])
            if len(slots) == 2:
                z = next(i for i, a in enumerate(self.gyro_axes) if a[1] == "z")
                slots += (self.gyro_slots[z],)
                invert += (self.gyro_invert[z] * (1 if self.gyro_axes[z][0] == "+" else -1),)
                axes += ("+z",)
        unknown = [s for s in slots if s not in self.gyro_slots]
        if unknown:
            raise ValueError(f"{where}: slot(s) {unknown} are not gyro slots of the profile {list(self.gyro_slots)}")
        if len(set(slots)) != len(slots):
            raise ValueError(f"{where}: slots {list(slots)} must be distinct")
        if any(i not in (-1, 1) for i in invert):
            raise ValueError(f"{where}: invert {list(invert)} must be +1 or -1 each")
        at = [self.gyro_slots.index(s) for s in slots]
        return dataclasses.replace(self, gyro_slots=slots, gyro_invert=invert, gyro_axes=axes,
                                   gyro_zero=tuple(self.gyro_zero[i] for i in at),
                                   gyro_per_dps=tuple(self.gyro_per_dps[i] for i in at))

    def with_gyro_zero_for_slots(self, slots, values) -> "Profile":
        """A copy with the zero levels of the given counts slots replaced (others kept)."""
        by_slot = dict(zip(slots, values))
        return dataclasses.replace(self, gyro_zero=tuple(float(by_slot.get(s, z))
                                                         for s, z in zip(self.gyro_slots, self.gyro_zero)))


def profile_names() -> list[str]:
    """Names of the shipped profiles."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def load_profile(name_or_path: str, options: dict[str, str] | None = None) -> Profile:
    """A shipped profile by name ("acc_gyro", "mpu6050", "mavlink") or one from a .toml path.

    options choose among a profile's ranges: acc_range_g, gyro_range_dps (values as strings).
    Raises ValueError naming the file and field on anything wrong.
    """
    text = str(name_or_path)
    if text in profile_names():
        path = PROFILE_DIR / f"{text}.toml"
    elif text.endswith(".toml") or "/" in text or Path(text).exists():
        path = Path(text)
    else:
        raise ValueError(f"unknown profile {text!r}: expected one of {', '.join(profile_names())} "
                         f"or the path of a .toml file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ValueError(f"{path}: cannot read the profile: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text file ({e.reason})") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    return profile_from_dict(data, str(path), options)


def add_profile_arguments(parser: argparse.ArgumentParser, default: str = "acc_gyro") -> None:
    """Add --profile NAME|PATH and the repeatable --profile-option KEY=VALUE to a parser."""
    # The help strings name their defaults themselves ("%(default)" in them keeps argparse's
    # ArgumentDefaultsHelpFormatter from appending another; ".0s" prints the empty list as nothing).
    parser.add_argument("--profile", default=default, metavar="NAME|PATH",
                        help=f"board profile: one of {', '.join(profile_names())} or the path of a "
                             f"profile .toml file, see docs/profiles.md (default: %(default)s)")
    parser.add_argument("--profile-option", action="append", default=[], metavar="KEY=VALUE",
                        help="choose among a profile's ranges, repeatable: acc_range_g=2|4|8|16 and "
                             "gyro_range_dps=250|500|1000|2000 for mpu6050 (default: the profile's "
                             "own)%(default).0s")


def profile_from_args(args: argparse.Namespace) -> Profile:
    """The profile chosen by --profile and --profile-option; ValueError with a clear message."""
    options = {}
    for item in getattr(args, "profile_option", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"--profile-option {item!r}: expected KEY=VALUE, e.g. acc_range_g=4")
        options[key.strip()] = value.strip()
    return load_profile(args.profile, options)


# -- reading a profile's data --------------------------------------------------------------------
_TOP = {"name", "kind", "description", "channels", "adc_bits", "vref", "end_stops", "accelerometer", "gyroscope"}
_UNITS = {  # kind -> (zero, accelerometer sensitivity, gyro sensitivity) field names
    "analog": ("zero_v", "sensitivity_v_per_g", "sensitivity_v_per_dps"),
    "digital": ("zero_counts", "counts_per_g", "counts_per_dps"),
}


class _Fields:
    """One table of a profile file: typed access that names the file and field in every error."""

    def __init__(self, where: str, prefix: str, table):
        if not isinstance(table, dict):
            raise ValueError(f"{where}: {prefix.rstrip('.') or 'profile'}: expected a table")
        self.where, self.prefix, self.table = where, prefix, table

    def check_keys(self, known) -> None:
        unknown = sorted(set(self.table) - set(known))
        if unknown:
            raise ValueError(f"{self.where}: unknown key {self.prefix}{unknown[0]} "
                             f"(known here: {', '.join(sorted(known))})")

    def field(self, key: str) -> str:
        return self.prefix + key

    def section(self, key: str) -> "_Fields":
        """The sub-table key, which must be present."""
        if key not in self.table:
            raise ValueError(f"{self.where}: missing table [{self.field(key)}]")
        return _Fields(self.where, self.field(key) + ".", self.table[key])

    def get(self, key, kind, required=True, n=None):
        """The value of key as kind 'str', 'int', 'float', 'floats' (a number or n numbers), 'ints' or 'strs' (n)."""
        if key not in self.table:
            if required:
                raise ValueError(f"{self.where}: missing field {self.field(key)}")
            return None
        value = self.table[key]
        where = f"{self.where}: {self.field(key)}"
        if kind == "str":
            if not isinstance(value, str):
                raise ValueError(f"{where}: expected a string, got {value!r}")
            return value
        if kind == "float":
            return _number(where, value)
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{where}: expected an integer, got {value!r}")
            return value
        if kind == "floats":
            return _numbers(self.where, self.field(key), value, n, scalar_ok=True)
        if kind == "ints":
            return _ints(self.where, self.field(key), value, n)
        if kind == "strs":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value) or (n and len(value) != n):
                raise ValueError(f"{where}: expected a list of {n or 'some'} strings, got {value!r}")
            return tuple(value)
        raise TypeError(kind)


def _number(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _numbers(where: str, field: str, value, n: int | None, scalar_ok: bool = False) -> tuple[float, ...]:
    if scalar_ok and not isinstance(value, (list, tuple)):
        value = [value] * (n or 1)
    what = f"a number or a list of {n} numbers" if scalar_ok else f"a list of {n} numbers"
    if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
        raise ValueError(f"{where}: {field}: expected {what}, got {value!r}")
    try:
        return tuple(_number("", v) for v in value)
    except ValueError:
        raise ValueError(f"{where}: {field}: expected {what}, got {value!r}") from None


def _ints(where: str, field: str, value, n: int | None = None) -> tuple[int, ...]:
    if (not isinstance(value, (list, tuple)) or (n is not None and len(value) != n)
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise ValueError(f"{where}: {field}: expected a list of {n or 'some'} integers, got {value!r}")
    return tuple(value)


def _choose_range(sec: _Fields, range_key: str, per_key: str, option: str, options: dict) -> tuple:
    """(range, sensitivity table) of a sensor section, picking a row of its `ranges` if it has one."""
    chosen = options.pop(option, None)
    rows = sec.table.get("ranges")
    if rows is None:
        if chosen is not None:
            raise ValueError(f"{sec.where}: option {option}: the profile has no {sec.field('ranges')} "
                             f"to choose from")
        return sec.get(range_key, "float", required=False), sec
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{sec.where}: {sec.field('ranges')}: expected a list of tables")
    parsed = []
    for i, row in enumerate(rows):
        r = _Fields(sec.where, f"{sec.prefix}ranges[{i}].", row)
        r.check_keys({range_key, per_key})
        parsed.append((r.get(range_key, "float"), r))
    default = sec.get(range_key, "float")
    values = [v for v, _ in parsed]
    try:
        want = default if chosen is None else float(chosen)
    except ValueError:
        want = None
    if want not in values:
        shown = ", ".join(f"{v:g}" for v in values)
        if chosen is None:
            raise ValueError(f"{sec.where}: {sec.field(range_key)}: default {default:g} is not one of the "
                             f"ranges ({shown})")
        raise ValueError(f"{sec.where}: option {option}={chosen}: not one of the ranges in "
                         f"{sec.field('ranges')} ({shown})")
    row = parsed[values.index(want)][1]
    return want, row


def profile_from_dict(data: dict, where: str = "profile", options: dict[str, str] | None = None) -> Profile:
    """A Profile from the parsed contents of a profile file (where names it in errors)."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"{where}: unknown profile option {unknown[0]} (known: {', '.join(OPTIONS)})")
    chosen = tuple(sorted(options.items()))
    top = _Fields(where, "", data)
    top.check_keys(_TOP)
    name = top.get("name", "str")
    if not _NAME.match(name):
        raise ValueError(f"{where}: name: {name!r} must be letters, digits, '_', '.' or '-'")
    kind = top.get("kind", "str")
    if kind not in _UNITS:
        raise ValueError(f"{where}: kind: expected \"analog\" or \"digital\", got {kind!r}")
    zero_key, acc_key, gyro_key = _UNITS[kind]
    channels = top.get("channels", "strs", n=N_SLOTS)
    analog = {}
    if kind == "analog":
        analog["adc_bits"] = top.get("adc_bits", "int")
        if not 1 <= analog["adc_bits"] <= 31:
            raise ValueError(f"{where}: adc_bits: {analog['adc_bits']} is not in 1..31")
        analog["vref"] = top.get("vref", "float")
        if analog["vref"] <= 0:
            raise ValueError(f"{where}: vref: {analog['vref']} V must be positive")
        end_stops = (0, (1 << analog["adc_bits"]) - 1)
        if "end_stops" in data:
            raise ValueError(f"{where}: end_stops: an analog board's end stops are 0 and 2^adc_bits - 1")
    else:
        for key in ("adc_bits", "vref"):
            if key in data:
                raise ValueError(f"{where}: {key}: only for kind = \"analog\"")
        end_stops = top.get("end_stops", "ints", required=False, n=2)
        if end_stops is not None and not end_stops[0] < end_stops[1]:
            raise ValueError(f"{where}: end_stops: {list(end_stops)} must be [lowest, highest]")

    acc = top.section("accelerometer")
    acc.check_keys({"slots", zero_key, acc_key, "range_g", "ranges"})
    range_g, acc_rows = _choose_range(acc, "range_g", acc_key, "acc_range_g", options)
    acc_slots = acc.get("slots", "ints", n=3)
    acc_zero = acc.get(zero_key, "floats", n=3)
    acc_per_g = acc_rows.get(acc_key, "floats", n=3)

    gyro = top.section("gyroscope")
    gyro_kind = gyro.get("kind", "str")
    if gyro_kind == "seed_2axis":
        gyro.check_keys({"kind", "slots", zero_key, gyro_key, "invert", "range_dps", "ranges"})
        n = 2
    elif gyro_kind == "3axis":
        gyro.check_keys({"kind", "slots", zero_key, gyro_key, "axes", "range_dps", "ranges"})
        n = 3
    else:
        raise ValueError(f"{where}: gyroscope.kind: expected \"seed_2axis\" or \"3axis\", got {gyro_kind!r}")
    range_dps, gyro_rows = _choose_range(gyro, "range_dps", gyro_key, "gyro_range_dps", options)
    gyro_slots = gyro.get("slots", "ints", n=n)
    gyro_zero = gyro.get(zero_key, "floats", n=n)
    gyro_per_dps = gyro_rows.get(gyro_key, "floats", n=n)
    if gyro_kind == "seed_2axis":
        gyro_invert = gyro.get("invert", "ints", n=2)
        if any(i not in (-1, 1) for i in gyro_invert):
            raise ValueError(f"{where}: gyroscope.invert: {list(gyro_invert)} must be +1 or -1 each")
        gyro_axes = SEED_2AXIS_AXES
    else:
        gyro_axes = gyro.get("axes", "strs", n=3)
        if (any(len(a) != 2 or a[0] not in "+-" or a[1] not in AXES for a in gyro_axes)
                or sorted(a[1] for a in gyro_axes) != list(AXES)):
            raise ValueError(f"{where}: gyroscope.axes: {list(gyro_axes)} must name +x/-x, +y/-y and +z/-z "
                             f"once each")
        gyro_invert = (1, 1, 1)

    slots = acc_slots + gyro_slots
    if len(set(slots)) != len(slots) or not all(0 <= s < N_SLOTS for s in slots):
        raise ValueError(f"{where}: accelerometer.slots and gyroscope.slots {list(slots)} must be distinct "
                         f"and in 0..{N_SLOTS - 1}")
    unnamed = [s for s in slots if not channels[s]]
    if unnamed:
        raise ValueError(f"{where}: channels: slot {unnamed[0]} is used but has no name")
    for field, values in ((f"accelerometer.{acc_key}", acc_per_g), (f"gyroscope.{gyro_key}", gyro_per_dps)):
        if any(v == 0 for v in values):
            raise ValueError(f"{where}: {field}: sensitivities must be nonzero")
    for field, value in (("accelerometer.range_g", range_g), ("gyroscope.range_dps", range_dps)):
        if value is not None and not value > 0:
            raise ValueError(f"{where}: {field}: {value:g} must be positive")
    return Profile(name=name, kind=kind, channels=channels, acc_slots=acc_slots, acc_zero=acc_zero,
                   acc_per_g=acc_per_g, gyro_kind=gyro_kind, gyro_slots=gyro_slots, gyro_zero=gyro_zero,
                   gyro_per_dps=gyro_per_dps, gyro_invert=gyro_invert, gyro_axes=gyro_axes,
                   range_g=range_g, range_dps=range_dps, end_stops=end_stops,
                   description=top.get("description", "str", required=False) or "",
                   options=chosen, source=where, **analog)


profiles: dict[str, Profile] = {name: load_profile(name) for name in profile_names()}
"""The shipped profiles with their default options, by name."""
