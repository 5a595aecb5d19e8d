"""The `imubus eval` command line: parse, load, score, tune, report."""

import argparse
import shlex
import sys
from pathlib import Path

from imubus_contract import stopping
from imubus_contract.service import HelpFormatter

ALL = "all"


def add_parser(commands) -> None:
    """Register the `eval` subcommand."""
    p = commands.add_parser(
        "eval", help="score fusion algorithms against the ground truth of recordings",
        description="Run recordings with ground truth through fusion algorithms and report the inclination "
                    "error (RMSE, p95, max; during motion and overall), the convergence time from a start "
                    "90° off, the gyro-bias error where the true bias is known, and the speed; each recording's "
                    "time offset between the IMU and its reference (from the gyro and the reference's angular "
                    "rate) is estimated, reported, and the motion figures given again with it removed. Recordings: "
                    "CSV files t,ax,ay,az,gx,gy,gz,qw,qx,qy,qz[,moving] (s, m/s², rad/s; the BROAD layout), "
                    "or raw simulator recordings (imubus-acquire --source sim --record-csv FILE), calibrated "
                    "here with the calibrate package, or MCAP: imubus recordings with truth, and ROS 2 bags with a "
                    "sensor_msgs/msg/Imu topic and a ground-truth orientation topic (geometry_msgs/msg/PoseStamped "
                    "or QuaternionStamped, matched by header stamp). Writes results.md, results.json and PNG plots to --out "
                    "and prints the summary table.",
        formatter_class=HelpFormatter)
    p.add_argument("recordings", nargs="+", metavar="RECORDING",
                   help="CSV files, MCAP recordings or ROS 2 bags (MCAP files or rosbag2 directories) to evaluate on")
    p.add_argument("--topic", metavar="TOPIC", help="ROS 2 bags: the sensor_msgs/msg/Imu topic (default: the only one)")
    p.add_argument("--truth-topic", metavar="TOPIC",
                   help="ROS 2 bags: the ground-truth orientation topic, PoseStamped or QuaternionStamped "
                        "(default: the only one); the IMU frame's orientation in an earth frame with z up")
    p.add_argument("--algorithm", default=ALL, metavar="NAME[,NAME...]",
                   help=f"algorithms to evaluate, comma-separated, or '{ALL}' for every registered one "
                        "(list them with imubus-fuse --list-algorithms)")
    p.add_argument("--param", action="append", default=[], metavar="ALG.NAME=VALUE",
                   help="set a parameter of one algorithm (repeatable); see imubus-fuse --help for each "
                        "algorithm's parameters")
    p.add_argument("--out", default="eval-out", metavar="DIR", help="directory for results.md, results.json "
                   "and the plots (created if needed)")
    p.add_argument("--tune", action="append", default=[], metavar="ALG.PARAM=V1,V2,...",
                   help="grid of values to try (repeatable; several for one algorithm are combined); the value "
                        "with the least mean RMSE during motion on --tune-on is added as a tuned row")
    p.add_argument("--tune-on", nargs="+", action="extend", default=[], metavar="FILE",
                   help="training recordings for --tune; the tuned rows are reported on RECORDING...")
    p.add_argument("--raw-zero-rate", type=float, default=2.0, metavar="SECONDS",
                   help="raw simulator files: measure the gyro zero rate over their first SECONDS (as "
                        "imubus-calibrate --measure-zero-rate does); 0 keeps the datasheet zero rate, leaving "
                        "the board's gyro offset in the data as a known bias")
    p.add_argument("--doc", metavar="FILE.md",
                   help="also (re)write the algorithms' documentation with this run's summary table "
                        "(hand-written notes inside it are kept)")
    p.set_defaults(run=run)


def _progress(line: str) -> None:
    print(f"imubus eval: {line}", file=sys.stderr, flush=True)


def specs_from(algorithm: str, assignments: list[str]):
    """Specs for --algorithm and --param; ValueError on an unknown name or a bad parameter."""
    from imubus_fuse import filters

    from .metrics import Spec

    available = filters.names()
    names = available if algorithm.strip() == ALL else [n.strip() for n in algorithm.split(",") if n.strip()]
    unknown = [n for n in names if n not in available]
    if not names or unknown:
        raise ValueError(f"unknown algorithm {', '.join(unknown) or repr(algorithm)}; available: "
                         f"{', '.join(available)}, or {ALL}")
    per = {n: [] for n in dict.fromkeys(names)}
    for item in assignments:
        lhs, sep, rhs = item.partition("=")
        alg, dot, param = lhs.strip().rpartition(".")
        if not (sep and dot and alg):
            raise ValueError(f"--param {item!r} is not ALG.NAME=VALUE")
        if alg not in per:
            raise ValueError(f"--param {item}: {alg!r} is not among the evaluated algorithms ({', '.join(per)})")
        per[alg].append(f"{param}={rhs.strip()}")
    specs = []
    for name, items in per.items():
        label = name + (f" [{' '.join(items)}]" if items else "")
        spec = Spec(label, name, items)
        try:
            spec.make()
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
        specs.append(spec)
    return specs


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _unique_names(paths: list[str]) -> list[str]:
    names, seen = [], {}
    for p in paths:
        stem = Path(p).stem
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}~{seen[stem]}")
    return names


def run(args: argparse.Namespace) -> int:
    """Evaluate, write the outputs, print the summary; 0 on success, 2 on bad input."""
    stopping.release()  # offline: Ctrl-C interrupts
    from . import loaders, metrics, plots, report, timing, tune

    def fail(message: str) -> int:
        print(f"imubus eval: error: {message}", file=sys.stderr)
        return 2

    if args.tune and not args.tune_on:
        return fail("--tune needs --tune-on FILE... (the training recordings)")
    if args.tune_on and not args.tune:
        return fail("--tune-on needs at least one --tune ALG.PARAM=V1,V2,...")
    if args.raw_zero_rate < 0:
        return fail("--raw-zero-rate must not be negative")
    try:
        specs = specs_from(args.algorithm, args.param)
        grids = [tune.parse_grid(g) for g in args.tune]
        recordings = [loaders.load(p, args.raw_zero_rate, n, args.topic, args.truth_topic)
                      for p, n in zip(args.recordings, _unique_names(args.recordings))]
        train = [loaders.load(p, args.raw_zero_rate, topic=args.topic, truth_topic=args.truth_topic)
                 for p in args.tune_on]
    except ValueError as e:
        return fail(str(e))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return fail(f"{out}: cannot create: {e.strerror or e}")

    tunings = []
    for algorithm in dict.fromkeys(g.algorithm for g in grids):
        base = next((s for s in specs if s.name == algorithm), None) or metrics.Spec(algorithm, algorithm)
        try:
            t = tune.tune(base, [g for g in grids if g.algorithm == algorithm], train, _progress)
        except ValueError as e:
            return fail(str(e))
        tunings.append(t)
        kept = [a for a in base.assignments if a.partition("=")[0] not in {b.partition("=")[0] for b in t.best}]
        specs.append(metrics.Spec(f"{algorithm} tuned [{' '.join(t.best)}]", algorithm, kept + t.best, tuned=True))
        _progress(f"tuned {algorithm}: {' '.join(t.best)} ({report.split_text(t.train, [r.name for r in recordings if r.name not in t.train])})")

    results, plot_files, offsets = {}, {}, {}
    total, done = len(recordings) * len(specs), 0
    for rec in recordings:
        results[rec.name], errors = {}, {}
        offsets[rec.name] = off = timing.estimate(rec)
        _progress(f"{rec.name}: time offset " + ("n/a (too little rotation with truth)" if off is None else
                  f"{1e3 * off.seconds:+.2f} ms ({off.samples:+.2f} samples, correlation {off.correlation:.4f})"))
        shifted = None if off is None else timing.shifted_up(rec, off.seconds)
        for spec in specs:
            done += 1
            try:
                scores, err = metrics.evaluate(spec, rec, shifted)
            except Exception as e:  # one broken algorithm must not end the evaluation of the others
                results[rec.name][spec.label] = {"error": f"{type(e).__name__}: {e}"}
                _progress(f"[{done}/{total}] {rec.name} {spec.label}: failed: {type(e).__name__}: {e}")
                continue
            results[rec.name][spec.label] = scores
            errors[spec.label] = err
            conv = scores["convergence_s"]
            _progress(f"[{done}/{total}] {rec.name} {spec.label}: RMSE motion {report.fmt(scores['motion']['rmse_deg'])}°, "
                      f"overall {report.fmt(scores['overall']['rmse_deg'])}°, convergence "
                      f"{'never' if conv is None else f'{conv:.2f} s'}, {scores['samples_per_s']:,.0f} samples/s")
        stem = _safe(rec.name)
        files = {"error over time": f"error_{stem}.png", "bars": f"bars_{stem}.png"}
        plots.error_over_time(out / files["error over time"], rec.name, rec.t, rec.moving & rec.has_truth, errors)
        plots.bars(out / files["bars"], rec.name, results[rec.name])
        plot_files[rec.name] = files

    command = "imubus " + " ".join(shlex.quote(a) for a in getattr(args, "argv", ["eval"]))
    described = [{**r.describe(), "time_offset": None if offsets[r.name] is None else offsets[r.name].as_dict()}
                 for r in recordings]
    md, js = report.write(out, described, specs, results, tunings, plot_files, command)
    train = {n for t in tunings for n in t.train}
    summary = report.summary_table(specs, [r.name for r in recordings], results, train)
    timed = report.offset_section(specs, described, results, train)
    if args.doc:
        from . import doc

        try:
            doc.write(Path(args.doc), summary, out, tunings, [r.name for r in recordings], timed)
        except OSError as e:
            return fail(f"{args.doc}: cannot write: {e.strerror or e}")
        _progress(f"wrote {args.doc}")
    _progress(f"wrote {md}, {js} and {2 * len(recordings)} plots in {out}")
    print("RMSE during motion (°), best per recording in bold:")
    print(summary)
    if timed:
        print("\n".join(timed).rstrip())
    for t in tunings:
        print(report.split_text(t.train, [r.name for r in recordings if r.name not in t.train]))
    return 0
