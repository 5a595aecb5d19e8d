"""Command-line options shared by imubus-calibrate and its guided calibrations: the rest test."""

import argparse

from imubus_contract.service import positive_float

from .stillness import StillLimits


def add_still_arguments(group, defaults: StillLimits, window_help: str, window_alias: str) -> None:
    """The rest test's options (--still-window or window_alias, --still-*), defaults from `defaults`."""
    group.add_argument("--still-window", window_alias, dest="still_window", type=positive_float,
                       default=defaults.window_s, metavar="S", help=window_help)
    group.add_argument("--still-gyro-std", type=positive_float, default=defaults.gyro_std_dps, metavar="DPS",
                       help="at rest only if each gyro channel's standard deviation over the window is below "
                            "this, deg/s (else: rotating)")
    group.add_argument("--still-max-turn", type=positive_float, default=defaults.max_turn_deg, metavar="DEG",
                       help="at rest only if the accelerometer's direction turns less than this over the window, "
                            "deg (else: rotating; a steady rotation keeps the gyro steady and shows only here)")
    group.add_argument("--still-acc-std", type=positive_float, default=defaults.acc_std_g, metavar="G",
                       help="at rest only if each accelerometer axis' standard deviation about its trend over "
                            "the window is below this, g (else: shaking)")
    group.add_argument("--still-acc-tol", type=positive_float, default=defaults.acc_norm_tol_g, metavar="G",
                       help="at rest only if every |acc| is within 1 g ± this, g (else: accelerating)")


def still_limits(args: argparse.Namespace) -> StillLimits:
    """The rest test the options of add_still_arguments ask for."""
    return StillLimits(window_s=args.still_window, gyro_std_dps=args.still_gyro_std, acc_std_g=args.still_acc_std,
                       acc_norm_tol_g=args.still_acc_tol, max_turn_deg=args.still_max_turn)
