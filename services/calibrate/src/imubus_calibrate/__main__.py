"""imubus-calibrate: live (raw -> calibrated over Zenoh) or offline (--input RAW.csv --output CAL.csv)."""

import argparse
import sys

from imubus_contract.csvio import CsvError
from imubus_contract.service import make_parser

from . import offline, service
from .profiles import profiles
from .zero_rate import Stillness

DESCRIPTION = (
    "Convert raw ADC counts into SI units (m/s², rad/s) with a board profile (the seed's formulas 2 and 3). "
    "Live: subscribes imu/<device>/raw and publishes imu/<device>/calibrated, first measuring the gyro zero "
    "rate while the device is held still. Offline: with --input, converts a CSV file and opens no Zenoh session. "
    "Guided calibrations: `imubus-calibrate accel-6pos --help` and `imubus-calibrate axis-map --help`.")


def _positive(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"{value!r} must be a positive number")
    return x


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser: the common service options plus calibrate's own."""
    p = make_parser("calibrate", DESCRIPTION)
    p.add_argument("--profile", default="acc_gyro", choices=sorted(profiles),
                   help="board profile: ADC, sensitivities, zero levels and channel mapping")
    z = p.add_argument_group("gyro zero rate", "start-up measurement of VzeroRate while the device is still")
    z.add_argument("--zero-rate-window", type=_positive, default=Stillness.window_s, metavar="S",
                   help="length of one still window to average, seconds of sensor time")
    z.add_argument("--zero-rate-timeout", type=_positive, default=Stillness.timeout_s, metavar="S",
                   help="give up after this much sensor time without a still window and keep the "
                        "profile's values (samples stay flagged zero_rate_uncalibrated)")
    z.add_argument("--still-gyro-std", type=_positive, default=Stillness.gyro_std_dps, metavar="DPS",
                   help="still if each gyro channel's standard deviation is below this, deg/s")
    z.add_argument("--still-acc-tol", type=_positive, default=Stillness.acc_tol_g, metavar="G",
                   help="still if every |acc| is within 1 g ± this, g")
    z.add_argument("--skip-zero-rate", action="store_true",
                   help="do not measure; use the profile's datasheet VzeroRate (samples flagged "
                        "zero_rate_uncalibrated, calibration_id 0)")
    o = p.add_argument_group("offline", "convert a file instead of serving the bus (no Zenoh session)")
    o.add_argument("--input", metavar="RAW.csv",
                   help="CSV of raw counts: columns t (s) and the profile's channels, for acc_gyro "
                        "AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ; extra columns are ignored")
    o.add_argument("--output", metavar="CAL.csv",
                   help="CSV to write: t,ax,ay,az,gx,gy,gz (s, m/s², rad/s, sensor frame)")
    o.add_argument("--measure-zero-rate", type=_positive, metavar="SECONDS",
                   help="measure the gyro zero rate from the first SECONDS of the input, which must be "
                        "still (--still-gyro-std, --still-acc-tol); without it the profile's datasheet "
                        "values are used")
    return p


WIZARDS = ("accel-6pos", "axis-map")


def main(argv: list[str] | None = None) -> int:
    """Run imubus-calibrate; returns the exit code (0 on a clean stop, 2 on bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in WIZARDS:
        from .wizard import main as wizard

        return wizard(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    profile = profiles[args.profile]
    if args.input is None:
        if args.output is not None or args.measure_zero_rate is not None:
            parser.error("--output and --measure-zero-rate need --input")
        still = Stillness(window_s=args.zero_rate_window, timeout_s=args.zero_rate_timeout,
                          gyro_std_dps=args.still_gyro_std, acc_tol_g=args.still_acc_tol)
        return service.run(args, profile, still)
    if args.output is None:
        parser.error("--input needs --output")
    still = None
    if args.measure_zero_rate is not None:
        still = Stillness(window_s=args.measure_zero_rate, timeout_s=float("inf"),
                          gyro_std_dps=args.still_gyro_std, acc_tol_g=args.still_acc_tol)
    try:
        summary = offline.calibrate_file(args.input, args.output, profile, still)
    except (CsvError, offline.OfflineError) as e:
        print(f"imubus-calibrate: error: {e}", file=sys.stderr)
        return 2
    print(f"imubus-calibrate: {summary}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
