"""Physical constants and unit conversions, defined once for every imubus package.

On the bus everything is SI (m/s², rad/s, s). A value given in a unit that is not SI says so in its
name, with the suffix NON_SI gives for that unit (bias_max_dps, norm_scale_g), so that a number is
never read in the wrong unit; to_si converts it.
"""

import math

STANDARD_GRAVITY = 9.80665  # m/s² per g (1 g)
DEG = math.pi / 180.0  # rad per degree

# unit -> (the suffix a name in that unit ends with, SI units per one of it)
NON_SI = {
    "deg": ("_deg", DEG),
    "deg/s": ("_dps", DEG),
    "g": ("_g", STANDARD_GRAVITY),
    "g/s": ("_g_per_s", STANDARD_GRAVITY),
}
# The SI units (and SI derived units) imubus names no suffix for; "" is a pure number.
SI = frozenset({"", "s", "1/s", "1/s²", "Hz", "rad", "rad/s", "m/s²", "√s", "rad/s/√Hz", "rad/s/√s",
                "m/s²/√Hz"})


def to_si(value: float, unit: str) -> float:
    """value (in unit) in SI units; unit is one of SI or NON_SI."""
    if unit in NON_SI:
        return value * NON_SI[unit][1]
    if unit in SI:
        return value
    raise ValueError(f"unknown unit {unit!r}; known: {', '.join(sorted(SI | set(NON_SI)))}")


def si_name(name: str, unit: str) -> str:
    """The name of the same quantity in SI: its unit suffix removed (bias_max_dps -> bias_max)."""
    suffix = NON_SI.get(unit, ("",))[0]
    return name[:-len(suffix)] if suffix and name.endswith(suffix) else name
