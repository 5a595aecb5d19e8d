"""The interface every fusion filter follows: parameters, the input guard, outputs, the registry."""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from imubus_contract import frames, keys
from imubus_contract.messages import ACC_IGNORED, GAP, GYRO_SKIPPED, HAS_BIAS, INPUT_REJECTED

MAX_ACC = 1000.0  # m/s²; a larger reading is a broken sample, not a motion (about 100 g)
MAX_GYRO = 100.0  # rad/s; about 5700 deg/s, far beyond any gyro's range

# Why an input was rejected (or, for time_jump, why the filter re-initialised); counted per filter.
REASONS = ("gyro_nonfinite", "acc_nonfinite", "acc_zero", "acc_absurd", "gyro_absurd",
           "time_not_increasing", "time_jump", "numeric")

UP = (0.0, 0.0, 1.0)  # the output before the first usable accelerometer sample
NO_RATE = (0.0, 0.0, 0.0)  # rad/s; stands in for an untrusted gyro where a rate must be given


class ParamError(ValueError):
    """A parameter name or value that the algorithm does not accept."""


def param(default, *, ge=None, gt=None, le=None, lt=None, help=""):
    """A parameter field: its default (which fixes its type), its valid range and a help text."""
    return field(default=default, metadata={"ge": ge, "gt": gt, "le": le, "lt": lt, "help": help})


@dataclass(frozen=True)
class Params:
    """Parameters every filter has; each algorithm's Params dataclass extends this one."""

    max_dt: float = param(1.0, gt=0.0, help="s; a longer gap between samples re-initialises from the accelerometer")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = _coerce(f, getattr(self, f.name))
            object.__setattr__(self, f.name, value)
            _check_range(f, value)

    @classmethod
    def from_strings(cls, assignments: list[str] = ()) -> "Params":
        """Parameters from 'name=value' strings, typed by the fields' defaults; ParamError if invalid."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values = {}
        for item in assignments:
            name, sep, text = item.partition("=")
            name, text = name.strip(), text.strip()
            if not sep or not name:
                raise ParamError(f"parameter {item!r} is not NAME=VALUE")
            if name not in fields:
                raise ParamError(f"unknown parameter {name!r}; valid: {', '.join(fields)}")
            values[name] = _parse(fields[name], text)
        return cls(**values)

    @classmethod
    def describe(cls) -> str:
        """One line per parameter: name=default (range) help."""
        lines = []
        for f in dataclasses.fields(cls):
            limits = _range_text(f)
            lines.append(f"{f.name}={f.default}" + (f" ({limits})" if limits else "") + f": {f.metadata.get('help', '')}")
        return "\n".join(lines)


def _parse(f, text: str):
    kind = type(f.default)
    if kind is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ParamError(f"parameter {f.name}: {text!r} is not a boolean (true/false)")
    try:
        return kind(text)
    except ValueError:
        raise ParamError(f"parameter {f.name}: {text!r} is not a{'n' if kind is int else ''} {kind.__name__}") from None


def _coerce(f, value):
    kind = type(f.default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not kind:
        raise ParamError(f"parameter {f.name}: {value!r} is not a {kind.__name__}")
    if kind is float and not math.isfinite(value):
        raise ParamError(f"parameter {f.name}: {value!r} is not a finite number")
    return value


def _check_range(f, value) -> None:
    m = f.metadata
    ok = ((m.get("ge") is None or value >= m["ge"]) and (m.get("gt") is None or value > m["gt"])
          and (m.get("le") is None or value <= m["le"]) and (m.get("lt") is None or value < m["lt"]))
    if not ok:
        raise ParamError(f"parameter {f.name}={value!r} is out of range: must be {_range_text(f)}")


def _range_text(f) -> str:
    m = f.metadata
    parts = [f"{op} {m[key]}" for key, op in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<"))
             if m.get(key) is not None]
    return " and ".join(parts)


def normalize(v) -> tuple[float, float, float]:
    """v / |v| for a 3-vector of floats (hypot, so neither tiny nor huge readings lose precision)."""
    n = math.hypot(v[0], v[1], v[2])
    return (v[0] / n, v[1] / n, v[2] / n)


class Filter:
    """A 6D attitude filter: feed update() one calibrated sample at a time, read up / quaternion.

    Subclasses set `name` and `Params`, keep their state in reset(), and implement
    _initialise(gyro, acc) (set the attitude from one accelerometer reading) and
    _step(gyro, acc, dt) -> flags (acc is None when the accelerometer is not trusted); those
    whose state depends on the gyro beyond propagation override _step_without_gyro too.
    The base class guards the inputs, so _step only ever sees finite, plausible values.
    """

    name: ClassVar[str] = ""
    Params: ClassVar[type[Params]] = Params
    # False: the filter keeps only "up" and its quaternion is derived from it with yaw zero.
    native_quaternion: ClassVar[bool] = False

    def __init__(self, params: Params | None = None):
        if params is None:
            params = self.Params()
        if not isinstance(params, self.Params):
            raise ParamError(f"{self.name} takes {self.Params.__name__}, not {type(params).__name__}")
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Back to the state of a fresh filter: uninitialised, up = (0, 0, 1), counters at zero."""
        self.initialised = False
        self.rejected = dict.fromkeys(REASONS, 0)

    # -- outputs ------------------------------------------------------------------------------------
    @property
    def up(self) -> tuple[float, float, float]:
        """Unit "up" direction in the sensor frame (the seed's Rest)."""
        raise NotImplementedError

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        """Sensor-to-earth rotation w, x, y, z (earth z up); yaw zero unless native_quaternion."""
        return tuple(frames.quat_from_up(np.array(self.up)).tolist())

    @property
    def bias(self) -> tuple[float, float, float] | None:
        """Gyro bias estimate, rad/s, or None for filters that do not estimate one."""
        return None

    # -- the step -----------------------------------------------------------------------------------
    def update(self, gyro, acc, dt: float, acc_trusted: bool = True, gyro_trusted: bool = True) -> int:
        """Fuse one sample (gyro rad/s, acc m/s², dt s since the last accepted sample); return its flags.

        acc_trusted=False (e.g. a saturated accelerometer) propagates with the gyro only.
        gyro_trusted=False (e.g. a saturated gyro) propagates nothing: the gyro does not move the
        state, the accelerometer alone corrects it with the filter's usual weighting (GYRO_SKIPPED).
        An untrusted reading is not used, so it is not checked either.
        dt is not used by the sample that initialises the filter.
        """
        reason = self._check(gyro if gyro_trusted else None, acc if acc_trusted else None, dt)
        flags = HAS_BIAS if self.bias is not None else 0
        if reason is not None:
            self.rejected[reason] += 1
            return flags | INPUT_REJECTED
        if not acc_trusted:
            flags |= ACC_IGNORED
        if not gyro_trusted:
            flags |= GYRO_SKIPPED
            gyro = NO_RATE
        if self.initialised and (dt > self.params.max_dt or dt < -self.params.max_dt):
            # A clock jump (either way): integrating the gyro over it is meaningless, start again.
            self.rejected["time_jump"] += 1
            self.initialised = False
            flags |= GAP
        if not self.initialised:
            if acc_trusted:
                self._initialise(gyro, acc)
                self.initialised = True
            return flags | GYRO_SKIPPED
        before = self.up
        if gyro_trusted:
            flags |= self._step(gyro, acc if acc_trusted else None, dt)
        else:
            flags |= self._step_without_gyro(acc if acc_trusted else None, dt)
        if not _is_unit(self.up):
            # Never publish a broken state: restart from the last good one, as if the accelerometer read it.
            self.rejected["numeric"] += 1
            rejected = self.rejected
            self.reset()
            self.rejected = rejected
            self._initialise((0.0, 0.0, 0.0), before)
            self.initialised = True
            flags |= INPUT_REJECTED
        return flags

    def _check(self, gyro, acc, dt) -> str | None:
        """The reason to reject this sample, or None; gyro or acc is None when it is not going to be used."""
        if gyro is not None:
            gx, gy, gz = float(gyro[0]), float(gyro[1]), float(gyro[2])
            if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
                return "gyro_nonfinite"
            if math.hypot(gx, gy, gz) > MAX_GYRO:
                return "gyro_absurd"
        if acc is not None:
            ax, ay, az = float(acc[0]), float(acc[1]), float(acc[2])
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                return "acc_nonfinite"
            norm = math.hypot(ax, ay, az)
            if norm == 0.0:
                return "acc_zero"
            if norm > MAX_ACC:
                return "acc_absurd"
        if self.initialised and not (dt > 0.0) and not (dt < -self.params.max_dt):
            return "time_not_increasing"  # also catches a NaN dt
        return None

    def _initialise(self, gyro, acc) -> None:
        raise NotImplementedError

    def _step(self, gyro, acc, dt: float) -> int:
        raise NotImplementedError

    def _step_without_gyro(self, acc, dt: float) -> int:
        """A step the gyro does not move: the accelerometer alone corrects (acc None: nothing changes).

        By default _step with the rate that propagates nothing: the filter's own bias estimate,
        which it subtracts, or zero. Filters that keep other gyro-driven state override this.
        """
        if acc is None:
            return 0
        return self._step(self.bias or NO_RATE, acc, dt)


def _is_unit(v) -> bool:
    n = math.hypot(*v)
    return math.isfinite(n) and abs(n - 1.0) < 1e-9


# -- registry ----------------------------------------------------------------------------------------
REGISTRY: dict[str, type[Filter]] = {}


def register(cls: type[Filter]) -> type[Filter]:
    """Class decorator: make a Filter subclass available by its name everywhere."""
    keys.check_name(cls.name, "algorithm")
    if not (isinstance(cls.Params, type) and issubclass(cls.Params, Params)):
        raise TypeError(f"{cls.__name__}.Params must extend filters.base.Params")
    if REGISTRY.get(cls.name, cls) is not cls:
        raise ValueError(f"algorithm name {cls.name!r} is registered twice")
    REGISTRY[cls.name] = cls
    return cls
