"""Decoded imubus batches and status reports -> rerun, one send_columns call per entity per batch.

Timelines: "sensor_time" (duration, from t_sensor_ns) and "host_time" (timestamp, from t_host_ns).
Entities (a plot entity holds one named series per column: the viewer's cost is per chunk, and one
entity per sensor sends a third of the chunks one entity per axis would):
    raw                                   ADC counts, series AdcRx..AdcGyroZ (AdcGyroZ skipped when GYRO_Z_ABSENT)
    calibrated/acc                        m/s², series x, y, z
    calibrated/gyro                       rad/s, series x, y, z (z skipped when GYRO_Z_ABSENT)
    attitude/<algorithm>/pose             Transform3D, quaternion x,y,z,w (w,x,y,z on the bus), and Arrows3D,
                                          the estimated up direction in the sensor frame (one chunk for both:
                                          data at the entity of a transform is drawn in its frame)
    attitude/<algorithm>/pose/box         Boxes3D (static), the sensor body
    attitude/<algorithm>/angles           degrees, series roll, pitch, axz, ayz
    truth/pose, truth/pose/box, truth/angles (roll, pitch)   likewise
    status/<service>                      TextLog, one line per report, and one when its liveliness token
                                          comes or goes (gone: it is no longer there, whatever it last reported)
    status/<service>/latency_ms           end-to-end latency, ms, series p50, p99
"""

import math
import time

import numpy as np
import rerun as rr

from imubus_contract import frames, messages

from .display import drawable

RAW, CALIBRATED, ATTITUDE, TRUTH, STATUS = "raw", "calibrated", "attitude", "truth", "status"
ACC, GYRO = "acc", "gyro"
RAW_CHANNELS = ("AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ", "AdcGyroZ")
AXES = ("x", "y", "z")
BOX_HALF_SIZES = (0.5, 0.3, 0.08)  # a flat board, longer along x, so its heading shows

_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (188, 189, 34), (23, 190, 207)]
TRUTH_COLOR = (160, 160, 160)


def quat_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from the bus's w,x,y,z to rerun's x,y,z,w."""
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


def _z_absent(batch: np.ndarray) -> bool:
    # The flag describes the board, so one sample carrying it is enough for the whole batch.
    return bool(np.any(batch["flags"] & messages.GYRO_Z_ABSENT))


class RerunMapper:
    """Writes imubus batches into one rerun recording; not thread-safe (call from one thread)."""

    def __init__(self, recording: rr.RecordingStream):
        self.rec = recording
        self.algorithms: set[str] = set()
        self.has_truth = False
        self._last_sensor_ns: int | None = None
        self.alive: dict[str, bool] = {}  # service -> its liveliness token is declared
        self._last_state: dict[str, str] = {}  # service -> the state its latest report said
        self._named: dict[str, tuple[str, ...]] = {}  # plot entity -> the series names logged for it

    # -- helpers --------------------------------------------------------------------------------
    def _indexes(self, batch: np.ndarray) -> list[rr.TimeColumn]:
        t_sensor = batch["t_sensor_ns"].astype(np.int64)
        self._last_sensor_ns = int(t_sensor[-1])
        return [rr.TimeColumn("sensor_time", duration=t_sensor.astype("timedelta64[ns]")),
                rr.TimeColumn("host_time", timestamp=batch["t_host_ns"].astype(np.int64).astype("datetime64[ns]"))]

    def _scalars(self, path: str, index: list, values, names: tuple[str, ...]) -> None:
        """One row of len(names) scalars per index entry, as named series of one entity."""
        values = np.asarray(values, float).reshape(-1, len(names))
        if self._named.get(path) != names:
            self._named[path] = names
            self.rec.log(path, rr.SeriesLines(names=list(names)), static=True)
        self.rec.send_columns(path, indexes=index,
                              columns=rr.Scalars.columns(scalars=values.ravel()).partition([len(names)] * len(values)))

    def _pose(self, root: str, index: list, q_wxyz: np.ndarray, up: np.ndarray) -> None:
        self.rec.send_columns(f"{root}/pose", indexes=index,
                              columns=[*rr.Transform3D.columns(quaternion=quat_xyzw(q_wxyz)),
                                       *rr.Arrows3D.columns(vectors=np.asarray(up, float))])

    def _body(self, root: str, name: str, color, fill: rr.components.FillMode) -> None:
        self.rec.log(f"{root}/pose/box", rr.Boxes3D(half_sizes=[BOX_HALF_SIZES], colors=[color], labels=[name],
                                                     fill_mode=fill), static=True)
        self.rec.log(f"{root}/pose", rr.Arrows3D.from_fields(colors=[color]), static=True)

    # -- one method per message kind ------------------------------------------------------------
    def raw(self, batch: np.ndarray) -> int:
        """Raw ADC counts; returns the number of samples written."""
        if not len(batch):
            return 0
        index = self._indexes(batch)
        channels = 5 if _z_absent(batch) else 6
        self._scalars(RAW, index, batch["counts"][:, :channels], RAW_CHANNELS[:channels])
        return len(batch)

    def calibrated(self, batch: np.ndarray) -> int:
        """Calibrated accelerometer (m/s²) and gyroscope (rad/s); returns the number of samples written."""
        if not len(batch):
            return 0
        index = self._indexes(batch)
        self._scalars(f"{CALIBRATED}/{ACC}", index, batch["acc"], AXES)
        gyro_axes = AXES[:2] if _z_absent(batch) else AXES
        self._scalars(f"{CALIBRATED}/{GYRO}", index, batch["gyro"][:, :len(gyro_axes)], gyro_axes)
        return len(batch)

    def attitude(self, algorithm: str, batch: np.ndarray) -> tuple[int, int]:
        """One algorithm's attitude; returns (written, skipped) where skipped rows had a non-finite quaternion."""
        good = drawable("attitude", batch)
        batch, skipped = batch[good], int(np.count_nonzero(~good))
        if not len(batch):
            return 0, skipped
        root = f"{ATTITUDE}/{algorithm}"
        if algorithm not in self.algorithms:
            self.algorithms.add(algorithm)
            color = _PALETTE[(len(self.algorithms) - 1) % len(_PALETTE)]
            self._body(root, algorithm, color, rr.components.FillMode.Solid)
        index = self._indexes(batch)
        self._pose(root, index, batch["q"], batch["rest"])
        names = ("roll", "pitch", "axz", "ayz")
        self._scalars(f"{root}/angles", index, np.degrees(np.stack([batch[n] for n in names], axis=1)), names)
        return len(batch), skipped

    def truth(self, batch: np.ndarray) -> tuple[int, int]:
        """Ground truth; returns (written, skipped) where skipped rows had a non-finite quaternion."""
        good = drawable("truth", batch)
        batch, skipped = batch[good], int(np.count_nonzero(~good))
        if not len(batch):
            return 0, skipped
        if not self.has_truth:
            self.has_truth = True
            self._body(TRUTH, "truth", TRUTH_COLOR, rr.components.FillMode.MajorWireframe)
        index = self._indexes(batch)
        self._pose(TRUTH, index, batch["q"], batch["up"])
        roll, pitch = frames.roll_pitch_from_up(batch["up"])
        self._scalars(f"{TRUTH}/angles", index, np.degrees(np.stack([roll, pitch], axis=1)), ("roll", "pitch"))
        return len(batch), skipped

    def _status_index(self, t_ns) -> list:
        index = [rr.TimeColumn("host_time", timestamp=np.array([int(t_ns)]).astype("datetime64[ns]"))] \
            if isinstance(t_ns, int) else []
        if self._last_sensor_ns is not None:
            # Stamped with the latest sensor time too, so the health view follows the sensor timeline.
            index.append(rr.TimeColumn("sensor_time", duration=np.array([self._last_sensor_ns]).astype("timedelta64[ns]")))
        if not index:
            index = [rr.TimeColumn("host_time", timestamp=np.array([0]).astype("datetime64[ns]"))]
        return index

    def liveliness(self, service: str, alive: bool, t_ns: int | None = None) -> None:
        """A service's liveliness token was declared (alive) or withdrawn at t_ns (default now): a status line."""
        was = self.alive.get(service)
        self.alive[service] = alive
        if alive:
            text, level = (f"{service} back: its liveliness token is declared again", "INFO") if was is False \
                else (f"{service} alive: its liveliness token is declared", "DEBUG")
        elif self._last_state.get(service) == "stopped":
            text, level = f"{service} stopped: its liveliness token is withdrawn", "WARN"
        else:
            text, level = (f"{service} gone: its liveliness token is withdrawn (it crashed, was killed or lost its "
                           f"link); its last status no longer holds", "ERROR")
        self.rec.send_columns(f"{STATUS}/{service}", indexes=self._status_index(t_ns or time.time_ns()),
                              columns=rr.TextLog.columns(text=[text], level=[level]))

    def status(self, service: str, report: dict) -> None:
        """One JSON status report: a text line with counters and rates, plus latency series when present.

        A report from a service whose token is withdrawn (one still on its way) is marked so, as a warning.
        """
        index = self._status_index(report.get("time_ns"))
        state = str(report.get("state", "?"))
        self._last_state[service] = state
        level = {"running": "INFO", "starting": "DEBUG", "stopped": "WARN"}.get(state, "WARN")
        if any(k.startswith("dropped_") and v for k, v in (report.get("counters") or {}).items()):
            level = "WARN" if level == "INFO" else level
        text = format_status(report)
        if self.alive.get(service) is False and state != "stopped":
            text, level = text + " (gone: no liveliness token)", "WARN"
        self.rec.send_columns(f"{STATUS}/{service}", indexes=index,
                              columns=rr.TextLog.columns(text=[text], level=[level]))
        latency = report.get("latency_ms")
        if isinstance(latency, dict):
            values = [latency.get(q) for q in ("p50", "p99")]
            if all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                self._scalars(f"{STATUS}/{service}/latency_ms", index, [values], ("p50", "p99"))


def format_status(report: dict) -> str:
    """One readable line from a status report: state, uptime, counters with rates, latency."""
    counters = report.get("counters") or {}
    rates = report.get("rates_hz") or {}
    parts = [f"{report.get('service', '?')} {report.get('state', '?')}"]
    if isinstance(report.get("uptime_s"), (int, float)):
        parts.append(f"up {report['uptime_s']:.1f} s")
    for k in sorted(counters):
        rate = rates.get(k)
        parts.append(f"{k}={counters[k]}" + (f" ({rate:g}/s)" if isinstance(rate, (int, float)) and rate else ""))
    latency = report.get("latency_ms")
    if isinstance(latency, dict) and all(isinstance(latency.get(q), (int, float)) for q in ("p50", "p99")):
        parts.append(f"latency p50 {latency['p50']:.2f} ms p99 {latency['p99']:.2f} ms")
    return ", ".join(parts)
