"""Run a filter over a batch of samples and fill ATTITUDE records from its outputs (pure, no I/O)."""

import dataclasses
from dataclasses import dataclass

import numpy as np
from imubus_contract import frames, messages
from imubus_contract.messages import (ACC_SATURATED, GAP, GYRO_SATURATED, GYRO_Z_ABSENT, HAS_BIAS,
                                      INPUT_REJECTED, RESTART, ZERO_RATE_UNCALIBRATED)

from .filters.base import Filter

# Input flags that still describe the attitude computed from the sample, so they are passed on.
PASSED_ON = GAP | RESTART | ZERO_RATE_UNCALIBRATED | ACC_SATURATED | GYRO_SATURATED | GYRO_Z_ABSENT


@dataclass
class Result:
    """A filter's outputs for N samples."""

    up: np.ndarray  # (N, 3) unit "up" in the sensor frame
    q: np.ndarray  # (N, 4) sensor-to-earth w, x, y, z
    bias: np.ndarray  # (N, 3) rad/s, zeros where the HAS_BIAS flag is not set
    flags: np.ndarray  # (N,) u4, the filter's own attitude flags


class Runner:
    """Feeds one filter batch after batch, keeping the time of the last accepted sample between batches."""

    def __init__(self, filter: Filter):
        self.filter = filter
        filter.reset()  # the first sample of a run initialises
        self._t_last = None
        self._calibration = None  # calibration_id of the last sample
        self.restarts = 0  # restarts on a new calibration
        self.stream_restarts = 0  # restarts at a RESTART sample after the first

    def _without_z_gyro(self) -> None:
        """The stream has no Z gyro: a filter that can treat that rate as unknown is told so."""
        f = self.filter
        if getattr(f.params, "gyro_z_absent", None) is False:
            f.params = dataclasses.replace(f.params, gyro_z_absent=True)
            f.reset()

    def run(self, t, gyro, acc, in_flags=None, calibration_id=None) -> Result:
        """Fuse N samples: t (N,) in s (float) or ns (integer), gyro (N, 3) rad/s, acc (N, 3) m/s².

        in_flags (N,) are the samples' own flags: an ACC_SATURATED sample does not use its
        accelerometer, a GYRO_SATURATED one does not use its gyro, and at a RESTART one (the source
        started again: its time may go back) the filter starts afresh. calibration_id (N,) names the
        calibration each sample was converted with: where it changes (a new gyro zero, which
        calibrate measures only while the device is still), the filter restarts from that
        sample's accelerometer, dropping what the old zero's error had integrated.
        """
        n = len(t)
        starts = set()
        if in_flags is not None:
            starts |= set(np.flatnonzero(np.asarray(in_flags) & RESTART).tolist())
            self.stream_restarts += len(starts - {0} if self._t_last is None else starts)
        if calibration_id is not None and n:
            ids = np.asarray(calibration_id)
            changes = set((np.flatnonzero(ids[1:] != ids[:-1]) + 1).tolist())
            if self._calibration is not None and ids[0] != self._calibration:
                changes.add(0)
            self._calibration = ids[-1]
            self.restarts += len(changes)
            starts |= changes
        if not starts:
            return self._segment(t, gyro, acc, in_flags)
        in_flags = np.zeros(n, dtype=np.uint32) if in_flags is None else in_flags
        bounds = sorted(starts | {0, n})
        parts = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a in starts:
                self.filter.reset()
                self._t_last = None
            parts.append(self._segment(t[a:b], gyro[a:b], acc[a:b], in_flags[a:b]))
        return Result(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Result)))

    def _segment(self, t, gyro, acc, in_flags) -> Result:
        """run() over samples of one calibration."""
        t = np.asarray(t)
        scale = 1e-9 if np.issubdtype(t.dtype, np.integer) else 1.0
        n = len(t)
        in_flags = np.zeros(n, dtype=np.uint32) if in_flags is None else np.asarray(in_flags, dtype=np.uint32)
        acc_ok = (in_flags & ACC_SATURATED) == 0
        gyro_ok = (in_flags & GYRO_SATURATED) == 0
        if self._t_last is None and n and in_flags[0] & GYRO_Z_ABSENT:
            self._without_z_gyro()
        return self._run_batch(t, scale, gyro, acc, acc_ok, gyro_ok)

    def _run_batch(self, t, scale, gyro, acc, acc_ok, gyro_ok) -> Result:
        """The filter's run_batch (update() per sample, at compiled speed); it gets dt since the previous sample."""
        n = len(t)
        prev = np.empty_like(t)
        prev[1:] = t[:-1]
        if n:
            prev[0] = t[0] if self._t_last is None else self._t_last
        out = self.filter.run_batch(np.asarray(gyro, dtype=float).reshape(n, 3), np.asarray(acc, dtype=float).reshape(n, 3),
                                    (t - prev) * scale, acc_ok, gyro_ok)
        flags = np.asarray(out.flags, dtype=np.uint32)
        accepted = np.flatnonzero((flags & INPUT_REJECTED) == 0)
        if len(accepted):
            self._t_last = t[accepted[-1]].item()
        bias = np.zeros((n, 3))
        if out.bias is not None:
            has = (flags & HAS_BIAS) != 0
            bias[has] = out.bias[has]
        return Result(up=np.ascontiguousarray(out.up), q=np.ascontiguousarray(out.q), bias=bias, flags=flags)


def run(filter: Filter, t, gyro, acc, in_flags=None) -> Result:
    """Fuse a whole recording from its first sample (the filter is reset first)."""
    return Runner(filter).run(t, gyro, acc, in_flags)


def records(result: Result, source: np.ndarray | None = None) -> np.ndarray:
    """ATTITUDE records from a Result; seq, times and the flags in PASSED_ON are copied from source."""
    n = len(result.flags)
    out = messages.empty(messages.Kind.ATTITUDE, n)
    up = result.up
    rx, ry, rz = up[:, 0], up[:, 1], up[:, 2]
    out["q"] = result.q
    out["rest"] = up
    out["axz"] = np.arctan2(rx, rz)
    out["ayz"] = np.arctan2(ry, rz)
    out["axr"] = np.arccos(np.clip(rx, -1.0, 1.0))
    out["ayr"] = np.arccos(np.clip(ry, -1.0, 1.0))
    out["azr"] = np.arccos(np.clip(rz, -1.0, 1.0))
    out["roll"], out["pitch"] = frames.roll_pitch_from_up(up)
    out["bias"] = result.bias
    flags = result.flags.astype(np.uint32)
    if source is not None:
        out["seq"] = source["seq"]
        out["t_sensor_ns"] = source["t_sensor_ns"]
        out["t_host_ns"] = source["t_host_ns"]
        flags |= source["flags"] & np.uint32(PASSED_ON)
    out["flags"] = flags
    return out
