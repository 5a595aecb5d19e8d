"""Calibration files: versioned TOML holding what a calibration measured, with a content id."""

import dataclasses
import functools
import json
import math
import numbers
import os
import re
import tomllib
import zlib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

FORMAT = "imubus-calibration"
VERSION = 1
METHODS = ("zero-rate", "accel-6pos", "axis-map")
ENV_DIR = "IMUBUS_CALIBRATION_DIR"
_CREATED = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ\Z")
_NAME = re.compile(r"[A-Za-z0-9_.-]+\Z")
_TOP = ("format", "version", "id", "created", "board", "device", "methods", "gyro", "accel", "axis_map")
_SECTIONS = {"gyro": ("slots", "zero"), "accel": ("offset_g", "matrix", "residual_g"),
             "axis_map": ("slots", "invert")}


@dataclass(frozen=True)
class GyroZero:
    """Zero-rate level of gyro channels, in the profile's raw units (V analog, counts digital)."""

    slots: tuple[int, ...]  # the counts slot of each level
    zero: tuple[float, ...]


@dataclass(frozen=True)
class AccelCorrection:
    """corrected_g = matrix @ (reading_g - offset_g), reading_g from the profile's datasheet values."""

    offset_g: tuple[float, float, float]
    matrix: tuple[tuple[float, float, float], ...]  # 3 rows of 3
    residual_g: tuple[float, ...] = ()  # fit residual per position, g (accel-6pos)


@dataclass(frozen=True)
class AxisMap:
    """Gyro wiring found by the axis-map procedure: slot k with sign invert[k] feeds role k.

    seed_2axis roles: RateAxz, RateAyz; 3axis roles: body x, y (and z).
    """

    slots: tuple[int, ...]
    invert: tuple[int, ...]


@dataclass(frozen=True)
class Calibration:
    """One calibration of one board and device; id is a CRC-32 of its contents (not of created)."""

    board: str  # the profile it applies to
    device: str
    methods: tuple[str, ...]  # how it was obtained, e.g. ("zero-rate", "axis-map")
    created: str  # UTC, "YYYY-MM-DDTHH:MM:SSZ"
    gyro: GyroZero | None = None
    accel: AccelCorrection | None = None
    axis_map: AxisMap | None = None

    def __post_init__(self):
        _check(self)

    @functools.cached_property  # frozen: computed once, not for every batch's status detail
    def id(self) -> str:
        """8 hex digits: CRC-32 of the canonical JSON of everything but id and created (never 0)."""
        canonical = json.dumps(_content(self), sort_keys=True, separators=(",", ":"))
        return f"{zlib.crc32(canonical.encode()) or 1:08x}"

    @property
    def bus_id(self) -> int:
        """The id as the calibration_id of calibrated samples (nonzero; 0 means profile only)."""
        return int(self.id, 16)

    @classmethod
    def new(cls, board: str, device: str, methods, gyro_zero=None, accel_offset_g=None, accel_matrix=None,
            residual_g=None, axis_map=None, gyro_slots=None, created: str | None = None) -> "Calibration":
        """A calibration created now. gyro_zero needs gyro_slots (the counts slot of each level)
        unless axis_map (an AxisMap, a {"slots", "invert"} dict or a (slots, invert) pair) gives them.
        accel_matrix defaults to the identity when only accel_offset_g is given."""
        if isinstance(axis_map, dict):
            axis_map = (axis_map["slots"], axis_map["invert"])
        if axis_map is not None and not isinstance(axis_map, AxisMap):
            slots, invert = axis_map
            axis_map = AxisMap(_integers(slots), _integers(invert))
        gyro = None
        if gyro_zero is not None:
            if gyro_slots is None:
                if axis_map is None:
                    raise ValueError("gyro_zero needs gyro_slots: the counts slot of each zero level")
                gyro_slots = axis_map.slots
            gyro = GyroZero(_integers(gyro_slots), tuple(float(z) for z in gyro_zero))
        accel = None
        if accel_offset_g is not None or accel_matrix is not None:
            offset = (0.0, 0.0, 0.0) if accel_offset_g is None else accel_offset_g
            matrix = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) if accel_matrix is None else accel_matrix
            accel = AccelCorrection(tuple(float(v) for v in offset),
                                    tuple(tuple(float(v) for v in row) for row in matrix),
                                    tuple(float(v) for v in (residual_g if residual_g is not None else ())))
        return cls(board=board, device=device, methods=tuple(methods), created=created or now_utc(),
                   gyro=gyro, accel=accel, axis_map=axis_map)

    def merged(self, other: "Calibration") -> "Calibration":
        """This calibration updated by other (same board): other's sections and device win, methods join."""
        if other.board != self.board:
            raise ValueError(f"cannot merge a calibration of board {other.board!r} into one of {self.board!r}")
        methods = self.methods + tuple(m for m in other.methods if m not in self.methods)
        return Calibration(board=self.board, device=other.device, methods=methods, created=now_utc(),
                           gyro=other.gyro or self.gyro, accel=other.accel or self.accel,
                           axis_map=other.axis_map or self.axis_map)

    def to_toml(self) -> str:
        """The file's text: the fixed layout that from_toml reads back to the same text."""
        lines = [f"format = {_str(FORMAT)}", f"version = {VERSION}", f"id = {_str(self.id)}",
                 f"created = {_str(self.created)}", f"board = {_str(self.board)}",
                 f"device = {_str(self.device)}", f"methods = [{', '.join(_str(m) for m in self.methods)}]"]
        if self.gyro:
            lines += ["", "[gyro]", f"slots = {_list(self.gyro.slots)}", f"zero = {_list(self.gyro.zero)}"]
        if self.accel:
            rows = ", ".join(_list(r) for r in self.accel.matrix)
            lines += ["", "[accel]", f"offset_g = {_list(self.accel.offset_g)}", f"matrix = [{rows}]"]
            if self.accel.residual_g:
                lines.append(f"residual_g = {_list(self.accel.residual_g)}")
        if self.axis_map:
            lines += ["", "[axis_map]", f"slots = {_list(self.axis_map.slots)}",
                      f"invert = {_list(self.axis_map.invert)}"]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, text: str, where: str = "calibration") -> "Calibration":
        """Parse a calibration file's text; ValueError naming `where` and the field on anything wrong."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{where}: not valid TOML: {e}") from None
        fmt = data.get("format")
        if fmt != FORMAT:
            raise ValueError(f"{where}: format: expected {FORMAT!r}, got {fmt!r}: not an imubus calibration file")
        version = data.get("version")
        if version != VERSION or isinstance(version, bool):
            raise ValueError(f"{where}: version: {version!r} is not supported (this imubus reads version "
                             f"{VERSION}); use the imubus that wrote it or calibrate again")
        unknown = sorted(set(data) - set(_TOP))
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]} (known: {', '.join(_TOP)})")
        for key in ("id", "created", "board", "device", "methods"):
            if key not in data:
                raise ValueError(f"{where}: missing field {key}")
        sections = {}
        for name, keys in _SECTIONS.items():
            if name not in data:
                continue
            table = data[name]
            if not isinstance(table, dict):
                raise ValueError(f"{where}: {name}: expected a table [{name}]")
            bad = sorted(set(table) - set(keys))
            if bad:
                raise ValueError(f"{where}: unknown key {name}.{bad[0]} (known: {', '.join(keys)})")
            required = [k for k in keys if k != "residual_g"]
            missing = [k for k in required if k not in table]
            if missing:
                raise ValueError(f"{where}: missing field {name}.{missing[0]}")
            sections[name] = table
        g, a, m = sections.get("gyro"), sections.get("accel"), sections.get("axis_map")
        try:
            cal = cls(board=data["board"], device=data["device"], methods=_tuple(data["methods"]),
                      created=data["created"],
                      gyro=GyroZero(_tuple(g["slots"]), _reals(g["zero"])) if g else None,
                      accel=AccelCorrection(_reals(a["offset_g"]), tuple(_reals(r) for r in _seq(a["matrix"])),
                                            _reals(a.get("residual_g", []))) if a else None,
                      axis_map=AxisMap(_tuple(m["slots"]), _tuple(m["invert"])) if m else None)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        if data["id"] != cal.id:
            raise ValueError(f"{where}: id: {data['id']!r} does not match the contents (expected "
                             f"{cal.id!r}): the file was edited or damaged; if the edit is meant, "
                             f"set id = \"{cal.id}\"")
        return cal

    @classmethod
    def load(cls, path) -> "Calibration":
        """Read a calibration file; ValueError naming the file and field on anything wrong."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as e:
            raise ValueError(f"{path}: cannot read the calibration: {e.strerror or e}") from None
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: not a text file ({e.reason})") from None
        return cls.from_toml(text, str(path))

    def save(self, path=None) -> Path:
        """Write the file (default: default_path(device, id)), creating its directory; returns the path."""
        path = Path(path) if path is not None else default_path(self.device, self.id)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.to_toml(), encoding="utf-8")
        os.replace(tmp, path)  # readers never see a half-written file
        return path


def now_utc() -> str:
    """The current UTC time as "YYYY-MM-DDTHH:MM:SSZ"."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def default_dir() -> Path:
    """Where calibrations are saved: $IMUBUS_CALIBRATION_DIR, else the user's data directory (XDG)."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR])
    data = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(data) / "imubus" / "calibrations"


def default_path(device: str, id: str, directory=None) -> Path:
    """<directory or default_dir()>/<device>-<id>.toml."""
    return Path(directory if directory is not None else default_dir()) / f"{device}-{id}.toml"


# -- checks and the writer's pieces -----------------------------------------------------------------
def _content(cal: Calibration) -> dict:
    d = {"format": FORMAT, "version": VERSION, "board": cal.board, "device": cal.device,
         "methods": list(cal.methods)}
    for name in _SECTIONS:
        section = getattr(cal, name)
        if section is not None:
            d[name] = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(section))).items()
                       if not (k == "residual_g" and not v)}
    return d


def _check(cal: Calibration) -> None:
    for key in ("board", "device"):
        value = getattr(cal, key)
        if not isinstance(value, str) or not _NAME.match(value):
            raise ValueError(f"{key}: {value!r} must be a non-empty name of letters, digits, '_', '.' or '-'")
    if not isinstance(cal.created, str) or not _CREATED.match(cal.created):
        raise ValueError(f"created: {cal.created!r} must be a UTC time like \"2026-12-12T08:30:00Z\"")
    if not all(isinstance(m, str) for m in cal.methods) or not cal.methods:
        raise ValueError(f"methods: {list(cal.methods)!r} must be a non-empty list of strings")
    unknown = [m for m in cal.methods if m not in METHODS]
    if unknown or len(set(cal.methods)) != len(cal.methods):
        raise ValueError(f"methods: {list(cal.methods)!r}: each must be one of {', '.join(METHODS)}, once")
    if cal.gyro is not None:
        _ints_in("gyro.slots", cal.gyro.slots, (2, 3), range(6), distinct=True)
        _floats("gyro.zero", cal.gyro.zero, len(cal.gyro.slots))
    if cal.accel is not None:
        _floats("accel.offset_g", cal.accel.offset_g, 3)
        if len(cal.accel.matrix) != 3:
            raise ValueError(f"accel.matrix: expected 3 rows of 3 numbers, got {len(cal.accel.matrix)} rows")
        for i, row in enumerate(cal.accel.matrix):
            _floats(f"accel.matrix row {i + 1}", row, 3)
        _floats("accel.residual_g", cal.accel.residual_g, None)
    if cal.axis_map is not None:
        _ints_in("axis_map.slots", cal.axis_map.slots, (2, 3), range(6), distinct=True)
        _ints_in("axis_map.invert", cal.axis_map.invert, (len(cal.axis_map.slots),), (-1, 1))


def _floats(field: str, values, n: int | None) -> None:
    ok = all(isinstance(v, float) and math.isfinite(v) for v in values)
    if not ok or (n is not None and len(values) != n):
        raise ValueError(f"{field}: expected {n if n is not None else 'a list of'} finite numbers, got {list(values)!r}")


def _ints_in(field: str, values, lengths, allowed, distinct=False) -> None:
    ok = all(isinstance(v, int) and not isinstance(v, bool) and v in allowed for v in values)
    if not ok or len(values) not in lengths or (distinct and len(set(values)) != len(values)):
        each = "each +1 or -1" if allowed == (-1, 1) else f"distinct slots in 0..{max(allowed)}"
        raise ValueError(f"{field}: {list(values)!r}: expected {' or '.join(map(str, lengths))} values, {each}")


def _integers(values) -> tuple:
    """Whole numbers (e.g. numpy integers) as Python ints; anything else is left for the checks."""
    return tuple(int(v) if isinstance(v, numbers.Integral) and not isinstance(v, bool) else v for v in values)


def _seq(value) -> list:
    if not isinstance(value, list):
        raise ValueError(f"expected a list, got {value!r}")
    return value


def _tuple(value) -> tuple:
    """A list from TOML as a tuple."""
    return tuple(_seq(value))


def _reals(value) -> tuple:
    """A list of numbers from TOML as a tuple, integers as floats (a level may be written 512)."""
    return tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in _seq(value))


def _str(s: str) -> str:
    return json.dumps(s)  # a JSON string of our restricted names is a valid TOML basic string


def _list(values) -> str:
    return "[" + ", ".join(repr(v) for v in values) + "]"
