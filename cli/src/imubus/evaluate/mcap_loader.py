"""MCAP recordings with ground truth for the evaluation: imubus's own, and ROS 2 bags with an IMU and a mocap topic.

imubus recording: the calibrated stream of its device (or its raw stream, calibrated here as a raw
CSV is) with the truth stream matched by seq. ROS 2 bag: an Imu topic and a PoseStamped or
QuaternionStamped topic, the truth matched to the IMU by header stamp (imubus_contract.bags).
Times become seconds from the first sample, so nanosecond stamps since 1970 lose nothing.
"""

import json
from pathlib import Path

import numpy as np
from imubus_contract import bags, codec, keys, recording

from . import loaders
from .loaders import MOVING_RULE, Recording, RecordingError, derive_moving, true_bias

NO_BIAS = "n/a: not known for this recording (only a simulator's truth is exact enough to derive it)"


def load(path, name: str, raw_zero_rate_s: float, topic: str | None = None,
         truth_topic: str | None = None) -> Recording:
    """The recording at path (a file, or a rosbag2 directory); RecordingError with one line if it cannot be evaluated."""
    try:
        found = bags.survey(path)
        devices = _devices(found)
        if devices and topic is None:
            return _imubus(found, devices, name, raw_zero_rate_s)
        return _bag(found, name, topic, truth_topic)
    except bags.BagError as e:
        raise RecordingError(str(e)) from None


def _devices(found: bags.Survey) -> dict[str, set[str]]:
    """device -> the data streams an imubus recording holds for it."""
    out: dict[str, set[str]] = {}
    for t in found.topics.values():
        if t.encoding != recording.IMUBUS_ENCODING:
            continue
        try:
            device, kind, sub = keys.parse(t.name)
        except ValueError:
            continue
        if sub is None and kind in ("raw", "calibrated", "truth"):
            out.setdefault(device, set()).add(kind)
    return out


def _imubus(found: bags.Survey, devices: dict[str, set[str]], name: str, raw_zero_rate_s: float) -> Recording:
    with_truth = {d: s for d, s in devices.items() if "truth" in s and s & {"raw", "calibrated"}}
    if not with_truth:
        raise RecordingError(f"{found.path}: no ground truth (an imu/<device>/truth stream next to the samples)")
    if len(with_truth) > 1:
        raise RecordingError(f"{found.path}: several devices with ground truth ({', '.join(sorted(with_truth))})")
    device, held = next(iter(with_truth.items()))
    stream = "calibrated" if "calibrated" in held else "raw"
    wanted = {keys.truth(device): "truth", getattr(keys, stream)(device): stream}
    parts: dict[str, list] = {"truth": [], stream: []}
    sim = False
    reading = recording.Reading(found.path)
    for e in recording.read(found.path, reading):
        if e.topic in wanted and e.encoding == recording.IMUBUS_ENCODING:
            try:
                parts[wanted[e.topic]].append(codec.decode(e.data)[1])
            except codec.CodecError:
                continue  # counted by nobody: a payload damaged in the file
        elif e.topic == keys.status(device, "acquire") and not sim:
            sim = _from_simulator(e.data)
    samples = np.concatenate(parts[stream]) if parts[stream] else np.zeros(0)
    truth = np.concatenate(parts["truth"]) if parts["truth"] else np.zeros(0)
    if len(samples) < 2:
        raise RecordingError(f"{found.path}: fewer than two {stream} samples of device {device}")
    _check_one_run(found.path, samples)
    t = (samples["t_sensor_ns"] - samples["t_sensor_ns"][0]) / 1e9
    q = _by_seq(samples["seq"], truth)
    note = f"imubus recording, device {device}, {stream} stream"
    if reading.problem:
        note += f"; {reading.problem}"
    if stream == "calibrated":
        gyro, acc, flags = samples["gyro"].astype(float), samples["acc"].astype(float), samples["flags"].copy()
        kind = "mcap"
    else:
        gyro, acc, flags, summary = _calibrate_raw(found.path, t, samples["counts"], raw_zero_rate_s)
        note += f"; {summary}"
        kind = "mcap raw"
    bias, bias_source = (true_bias(t, gyro, q), "gyro minus the simulator's exact rate, mean over "
                         f"{loaders.BIAS_WINDOW_S:g} s windows") if sim else (None, NO_BIAS)
    return Recording(name, found.path, kind, t, gyro, acc, q, derive_moving(t, q, acc), MOVING_RULE, bias,
                     bias_source, calibration=note, flags=flags)


def _from_simulator(status: bytes) -> bool:
    """Whether an acquire status report says its source was the simulator (whose truth is exact)."""
    try:
        return json.loads(status).get("detail", {}).get("source") == "sim"
    except (ValueError, AttributeError):
        return False


def _check_one_run(path: str, samples: np.ndarray) -> None:
    """Refuse a recording of several runs of its source: one time axis is evaluated at a time."""
    back = np.flatnonzero(np.diff(samples["t_sensor_ns"]) <= 0)
    if len(back):
        raise RecordingError(f"{path}: sensor time does not increase after seq {int(samples['seq'][back[0]])} "
                             "(the source restarted): replay one run with imubus-acquire --start/--end and record "
                             "it, or cut the recording")


def _by_seq(seq: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The truth quaternion (n, 4) of each sample's seq; NaN rows where none was recorded."""
    q = np.full((len(seq), 4), np.nan)
    if len(truth):
        order = np.argsort(truth["seq"], kind="stable")
        tseq = truth["seq"][order]
        i = np.clip(np.searchsorted(tseq, seq), 0, len(tseq) - 1)
        hit = tseq[i] == seq
        q[hit] = truth["q"][order][i[hit]]
    return loaders._unit_quaternions(q)


def _calibrate_raw(path: str, t: np.ndarray, counts: np.ndarray, zero_rate_s: float):
    """A raw stream calibrated here with the simulator's board profile, as a raw CSV is."""
    from imubus_calibrate import offline
    from imubus_calibrate.profiles import profiles
    from imubus_calibrate.stillness import StillLimits

    still = StillLimits(window_s=zero_rate_s) if zero_rate_s > 0 else None
    try:
        cal, summary = offline.calibrate_counts(t, counts.astype(np.int64), profiles[loaders.RAW_PROFILE], still)
    except offline.OfflineError as e:
        raise RecordingError(f"{path}: {e}") from None
    return cal["gyro"].astype(float), cal["acc"].astype(float), cal["flags"].copy(), summary


def _bag(found: bags.Survey, name: str, topic: str | None, truth_topic: str | None) -> Recording:
    imu = bags.choose(found, (bags.IMU,), topic)
    try:
        truth = bags.choose(found, bags.ORIENTATION_TYPES, truth_topic, what="ground-truth orientation",
                            option="--truth-topic")
    except bags.BagError as e:
        raise RecordingError(f"{e}: a bag is evaluated against a mocap orientation topic") from None
    samples, report = bags.read_imu(found.path, imu)
    if len(samples) < 2:
        raise RecordingError(f"{found.path}: fewer than two usable samples on {imu.name} ({report.describe()})")
    tt, tq, truth_report = bags.read_orientation(found.path, truth)
    q = bags.match_orientation(samples.stamp_ns, tt, tq)
    if not np.isfinite(q).any():
        raise RecordingError(f"{found.path}: no {truth.name} message close in time to the samples of {imu.name}")
    t = (samples.stamp_ns - samples.stamp_ns[0]) / 1e9
    note = f"ROS 2 bag: {report.describe()}; truth {truth_report.describe()}, matched by header stamp"
    return Recording(name, found.path, "ros2 bag", t, samples.gyro, samples.acc, q,
                     derive_moving(t, q, samples.acc), MOVING_RULE, None, NO_BIAS, calibration=note)


def is_mcap(path) -> bool:
    """Whether path is an MCAP file or a directory (a rosbag2 bag) rather than a CSV file."""
    p = Path(path)
    if p.is_dir():
        return True
    try:
        with p.open("rb") as f:
            return f.read(5) == b"\x89MCAP"
    except OSError:
        return False

