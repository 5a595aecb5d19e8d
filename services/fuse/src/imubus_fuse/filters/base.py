"""The interface every fusion filter follows: parameters with units and ranges, the outputs, the registry."""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from imubus_contract import keys, units

# Why an input was rejected (or, for time_jump, why the filter re-initialised); counted per filter.
REASONS = ("gyro_nonfinite", "acc_nonfinite", "acc_zero", "acc_absurd", "gyro_absurd",
           "time_not_increasing", "time_jump", "numeric")

UP = (0.0, 0.0, 1.0)  # the output before the first usable accelerometer sample
IDENTITY = (1.0, 0.0, 0.0, 0.0)

# One sample in, as every filter takes it (run_samples); all float64, so that update() fills it as one flat array.
NOT_FUSED = -2  # Filter.fuse_message(): left to the general path (a start in the message, or no fast path)

SAMPLE = np.dtype([("gyro", "<f8", 3), ("acc", "<f8", 3), ("dt", "<f8"), ("acc_ok", "<f8"), ("gyro_ok", "<f8")])


def samples(gyro, acc, dt, acc_trusted=None, gyro_trusted=None) -> np.ndarray:
    """n SAMPLE records from the arrays of run_batch (None: trusted)."""
    dt = np.asarray(dt, dtype=np.float64).reshape(-1)
    n = len(dt)
    inp = np.empty(n, dtype=SAMPLE)
    inp["gyro"] = np.asarray(gyro, dtype=np.float64).reshape(n, 3)
    inp["acc"] = np.asarray(acc, dtype=np.float64).reshape(n, 3)
    inp["dt"] = dt
    inp["acc_ok"] = 1.0 if acc_trusted is None else np.asarray(acc_trusted, dtype=bool).reshape(n)
    inp["gyro_ok"] = 1.0 if gyro_trusted is None else np.asarray(gyro_trusted, dtype=bool).reshape(n)
    return inp


class ParamError(ValueError):
    """A parameter name or value that the algorithm does not accept."""


def param(default, *, unit="", ge=None, gt=None, le=None, lt=None, help=""):
    """A parameter field: its default (which fixes its type), unit, valid range and a help text.

    unit is one of imubus_contract.units.SI or NON_SI; a name in a unit that is not SI ends with that
    unit's suffix (bias_max_dps), and compiled filters receive the value converted to SI.
    """
    return field(default=default, metadata={"unit": unit, "ge": ge, "gt": gt, "le": le, "lt": lt, "help": help})


@dataclass(frozen=True)
class Params:
    """Parameters every filter has; each algorithm's Params dataclass extends this one."""

    max_dt: float = param(1.0, unit="s", gt=0.0,
                          help="a longer gap between samples re-initialises from the accelerometer")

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
        """One line per parameter: name=default unit (range): help."""
        lines = []
        for f in dataclasses.fields(cls):
            limits = range_text(f)
            unit = f" {f.metadata['unit']}" if f.metadata.get("unit") else ""
            lines.append(f"{f.name}={f.default}{unit}" + (f" ({limits})" if limits else "")
                         + f": {f.metadata.get('help', '')}")
        return "\n".join(lines)

    def si(self) -> dict[str, float]:
        """Every parameter in SI units under its SI name (bias_max_dps=2 -> bias_max=0.0349), bools as 0/1."""
        return {units.si_name(f.name, f.metadata["unit"]): units.to_si(float(getattr(self, f.name)),
                                                                       f.metadata["unit"])
                for f in dataclasses.fields(self)}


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
        article = "an" if kind is int else "a"
        raise ParamError(f"parameter {f.name}: {text!r} is not {article} {kind.__name__}") from None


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
        raise ParamError(f"parameter {f.name}={value!r} is out of range: must be {range_text(f)}")


def range_text(f, ops=((">=", "ge"), (">", "gt"), ("<=", "le"), ("<", "lt"))) -> str:
    """A field's valid range as text, e.g. '>= 0.0 and <= 1.0' ('' when any value is valid)."""
    m = f.metadata
    return " and ".join(f"{op} {m[key]}" for op, key in ops if m.get(key) is not None)


@dataclass
class Batch:
    """A filter's outputs for n samples, as update() would have given them one by one."""

    up: np.ndarray  # (n, 3) unit "up" in the sensor frame (the seed's Rest)
    q: np.ndarray  # (n, 4) sensor-to-earth w, x, y, z (earth z up); yaw zero where the filter has none
    bias: np.ndarray | None  # (n, 3) gyro bias estimate, rad/s; None for filters that estimate none
    flags: np.ndarray  # (n,) u4, the filter's attitude flags


class Filter:
    """A 6D attitude filter: run_batch() many samples (run_samples() on records) or update() one; read up,
    quaternion and bias.

    Two kinds implement it: driver.KernelFilter (the state is a typed record moved by compiled code)
    and library.LibraryFilter (the state lives in a library stepped from Python). Both put every
    sample through the driver's guard, so a step only ever sees finite, plausible values, and its
    numeric safety net, so a broken state is never published. An offline_only filter needs the
    whole recording at once (run_batch); the live service refuses it.
    """

    name: ClassVar[str] = ""
    Params: ClassVar[type[Params]] = Params
    offline_only: ClassVar[bool] = False
    has_bias: ClassVar[bool] = False  # the bias output holds an estimate (HAS_BIAS)

    def __init__(self, params: Params | None = None):
        if params is None:
            params = self.Params()
        if not isinstance(params, self.Params):
            raise ParamError(f"{self.name} takes {self.Params.__name__}, not {type(params).__name__}")
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Back to the state of a fresh filter: uninitialised, up = (0, 0, 1), counters at zero."""
        self._counts = np.zeros(len(REASONS), dtype=np.int64)

    @property
    def rejected(self) -> dict[str, int]:
        """Samples rejected (and re-initialisations) since reset, by reason."""
        return dict(zip(REASONS, self._counts.tolist()))

    @property
    def initialised(self) -> bool:
        """Whether a trusted accelerometer reading has set the attitude since reset or the last time jump."""
        raise NotImplementedError

    @property
    def up(self) -> tuple[float, float, float]:
        """Unit "up" direction in the sensor frame (the seed's Rest)."""
        raise NotImplementedError

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        """Sensor-to-earth rotation w, x, y, z (earth z up); yaw zero for filters that keep only up."""
        raise NotImplementedError

    @property
    def bias(self) -> tuple[float, float, float] | None:
        """Gyro bias estimate, rad/s, or None for filters that do not estimate one."""
        raise NotImplementedError

    def run_batch(self, gyro, acc, dt, acc_trusted=None, gyro_trusted=None) -> Batch:
        """Fuse n samples: gyro (n, 3) rad/s, acc (n, 3) m/s², dt (n,) s since the previous sample.

        dt[0] counts from the last sample accepted before this batch; a rejected sample's time is
        carried over, so each step sees the time since the last accepted sample. acc_trusted (n,)
        False (e.g. a saturated accelerometer): propagate with the gyro only (ACC_IGNORED);
        gyro_trusted False (a saturated gyro): the gyro does not move the state, the accelerometer
        alone corrects it (GYRO_SKIPPED). None: all trusted. The state carries over to the next call.
        """
        return self.run_samples(samples(gyro, acc, dt, acc_trusted, gyro_trusted))

    def run_samples(self, inp: np.ndarray) -> Batch:
        """run_batch on n SAMPLE records (acc_ok, gyro_ok: 1.0 trusted, 0.0 not), as the live service builds them."""
        raise NotImplementedError

    def update(self, gyro, acc, dt: float, acc_trusted: bool = True, gyro_trusted: bool = True) -> int:
        """Fuse one sample (gyro rad/s, acc m/s², dt s since the last accepted sample); return its flags.

        The same as run_batch on that one sample. An untrusted reading is not used, so it is not
        checked either; dt is not used by the sample that initialises the filter.
        """
        if self.offline_only:
            raise TypeError(f"{self.name} is offline-only: it needs the whole recording (run_batch), "
                            "not one sample at a time")
        out = self.run_batch(np.array([gyro], dtype=float), np.array([acc], dtype=float), np.array([dt], dtype=float),
                             np.array([acc_trusted]), np.array([gyro_trusted]))
        return int(out.flags[0])

    def fuse_message(self, src, out, t_last: int, before: int) -> tuple[int, int]:
        """The live path (attitude.Runner.fuse): a message's CALIBRATED records src into as many ATTITUDE records
        out (two arrays, or two payloads), t_last the time (ns) before src[0] and before the calibration id of
        the samples before; (index of the last accepted sample or -1, its time or t_last). A filter without a
        fast path, or a message with a start (RESTART, another calibration id), is left to the general path:
        (NOT_FUSED, t_last)."""
        return NOT_FUSED, t_last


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
