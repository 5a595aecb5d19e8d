"""Physical constants and unit conversions, defined once for every imubus package."""

import math

STANDARD_GRAVITY = 9.80665  # m/s² per g (1 g)
DEG = math.pi / 180.0  # rad per degree
