"""imubus-calibrate: live (raw -> calibrated over Zenoh) or offline (--input RAW.csv --output CAL.csv)."""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from imubus_contract import stopping
from imubus_contract.csvio import CsvError
from imubus_contract.service import make_parser, positive_float

from . import offline, service
from .bias import BiasParams
from .calibration import Calibration, default_dir
from .convert import Conversion
from .options import add_still_arguments, still_limits
from .profiles import add_profile_arguments, profile_from_args
from .stillness import StillLimits
from .zero_rate import TIMEOUT_S

DESCRIPTION = (
    "Convert raw ADC counts into SI units (m/s², rad/s) with a board profile (the seed's formulas 2 and 3 for "
    "analog boards) and an optional calibration file. Live: subscribes imu/<device>/raw and publishes "
    "imu/<device>/calibrated, first measuring the gyro zero rate while the device is held still, then tracking "
    "the gyro bias whenever it rests; answers queries on imu/<device>/calibration (the calibration in force, "
    "JSON) and imu/<device>/calibration/zero_rate (start a new zero-rate measurement). Offline: with --input, "
    "converts a CSV file and opens no Zenoh session. Guided calibrations: `imubus-calibrate accel-6pos --help` "
    "and `imubus-calibrate axis-map --help`.")


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser: the common service options plus calibrate's own."""
    p = make_parser("calibrate", DESCRIPTION)
    add_profile_arguments(p)
    p.add_argument("--calibration", metavar="FILE",
                   help="calibration file to apply (see docs/calibration.md): its accelerometer correction, "
                        "axis map and gyro zero; the gyro zero serves until the start-up zero-rate "
                        "measurement succeeds; without it, the profile's datasheet values alone")
    p.add_argument("--calibration-dir", "--save-dir", metavar="DIR", type=Path, default=default_dir(),
                   help="where each new zero-rate measurement is saved as a calibration file "
                        "<device>-<id>.toml, merged with --calibration (env IMUBUS_CALIBRATION_DIR; "
                        "default %(default)s)")
    s = p.add_argument_group("rest", "when the device counts as at rest, for the zero-rate measurement, "
                             "--measure-zero-rate and the bias tracking alike: over a window of sensor time, "
                             "the gyro and the accelerometer vary little and the accelerometer's direction does "
                             "not turn (docs/calibration.md); a refusal names the motion")
    add_still_arguments(s, StillLimits(), "length of the window of sensor time in which rest is judged, s: the "
                        "zero rate is the mean over one window at rest, and the bias tracking judges the last "
                        "window before each sample", "--zero-rate-window")
    z = p.add_argument_group("gyro zero rate", "measurement of VzeroRate while the device is at rest, at start "
                             "and whenever imu/<device>/calibration/zero_rate is queried")
    z.add_argument("--zero-rate-timeout", type=positive_float, default=TIMEOUT_S, metavar="S",
                   help="give up after this much sensor time without a window at rest and keep the "
                        "profile's values (samples stay flagged zero_rate_uncalibrated)")
    z.add_argument("--skip-zero-rate", action="store_true",
                   help="do not measure at start; use the gyro zero of --calibration, else the profile's "
                        "datasheet VzeroRate (samples flagged zero_rate_uncalibrated, calibration_id 0)")
    b = p.add_argument_group("gyro bias", "online tracking of the gyro bias while the device rests")
    b.add_argument("--bias-tracking", choices=("on", "off"), default="on",
                   help=f"follow the gyro bias whenever the device has been at rest (the rest options) with "
                        f"every gyro axis below {BiasParams.threshold_dps:g} deg/s for {BiasParams.rest_s:g} s, "
                        f"with a {BiasParams.cutoff_hz:g} Hz corner; |bias| is limited to "
                        f"{BiasParams.max_bias_dps:g} deg/s; the published gyro has it removed")
    o = p.add_argument_group("offline", "convert a file instead of serving the bus (no Zenoh session)")
    o.add_argument("--input", metavar="RAW.csv",
                   help="CSV of raw counts: columns t (s) and the profile's channels, for acc_gyro "
                        "AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ; extra columns are ignored")
    o.add_argument("--output", metavar="CAL.csv",
                   help="CSV to write: t,ax,ay,az,gx,gy,gz (s, m/s², rad/s, sensor frame)")
    o.add_argument("--measure-zero-rate", type=positive_float, metavar="SECONDS",
                   help="measure the gyro zero rate from the first SECONDS of the input, which must be "
                        "at rest (the rest options, with this window); without it the profile's datasheet "
                        "values are used")
    return p


WIZARDS = ("accel-6pos", "axis-map")


def configure(args: argparse.Namespace):
    """(profile, calibration, rest limits or None) the options describe; ValueError if they do not fit."""
    profile = profile_from_args(args)
    calibration = Calibration.load(args.calibration) if args.calibration else None
    Conversion(profile, calibration)  # refuses a calibration made for another board
    if args.input is None:
        if args.output is not None or args.measure_zero_rate is not None:
            raise ValueError("--output and --measure-zero-rate need --input")
        return profile, calibration, still_limits(args)
    if args.output is None:
        raise ValueError("--input needs --output")
    if args.measure_zero_rate is None:
        return profile, calibration, None
    return profile, calibration, replace(still_limits(args), window_s=args.measure_zero_rate)


def main(argv: list[str] | None = None) -> int:
    """Run imubus-calibrate; returns the exit code (0 on a clean stop, 2 on bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in WIZARDS:
        from .wizard import main as wizard

        stopping.release()  # interactive: Ctrl-C interrupts
        return wizard(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        profile, calibration, still = configure(args)
    except ValueError as e:
        return parser.fail(str(e))
    if args.input is None:
        bias = BiasParams() if args.bias_tracking == "on" else None
        return service.run(args, profile, still, calibration, save_dir=args.calibration_dir, bias=bias)
    stopping.release()  # offline: Ctrl-C interrupts
    try:
        summary = offline.calibrate_file(args.input, args.output, profile, still, calibration)
    except (CsvError, offline.OfflineError) as e:
        print(f"imubus-calibrate: error: {e}", file=sys.stderr)
        return 2
    print(f"imubus-calibrate: {summary}", file=sys.stderr)
    return 0
