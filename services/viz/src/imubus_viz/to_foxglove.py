"""Decoded imubus batches and status reports -> Foxglove channels, served over the Foxglove WebSocket protocol.

Topics (log time: the sample's host receive time, ns since the Unix epoch):
    /raw                 JSON {t_sensor_s, AdcRx, ..., AdcGyroZ}                 ADC counts
    /calibrated          JSON {t_sensor_s, acc: {x,y,z} m/s², gyro: {x,y,z} rad/s}
    /attitude/<algorithm> JSON {t_sensor_s, roll, pitch, axz, ayz} degrees
    /truth               JSON {t_sensor_s, roll, pitch} degrees
    /tf                  foxglove.FrameTransform, parent "world" (z up), child <algorithm> or "truth":
                         the sensor-to-earth rotation (x,y,z,w)
    /status              foxglove.Log, one line per report or liveliness change (name: the service)
    /status/<service>    JSON, the service's status report as it came (for a table panel)
"""

import time

import numpy as np

from imubus_contract import frames

from .to_rerun import AXES, RAW_CHANNELS, format_status

WORLD = "world"


def _object(properties: dict) -> dict:
    return {"type": "object", "properties": properties}


_NUM = {"type": "number"}
_XYZ = _object({a: _NUM for a in AXES})
SCHEMAS = {
    "raw": _object({"t_sensor_s": _NUM, **{c: _NUM for c in RAW_CHANNELS}}),
    "calibrated": _object({"t_sensor_s": _NUM, "acc": _XYZ, "gyro": _XYZ}),
    "attitude": _object({"t_sensor_s": _NUM, **{a: _NUM for a in ("roll", "pitch", "axz", "ayz")}}),
    "truth": _object({"t_sensor_s": _NUM, "roll": _NUM, "pitch": _NUM}),
    "status": {"type": "object"},
}


class FoxgloveDrawer:
    """Logs imubus streams on Foxglove channels of one context; not thread-safe (call from one thread)."""

    def __init__(self, context):
        import foxglove
        from foxglove.channels import FrameTransformChannel, LogChannel

        self._fg, self.context = foxglove, context
        self._channels: dict[str, foxglove.Channel] = {}
        self._tf = FrameTransformChannel("/tf", context=context)
        self._log = LogChannel("/status", context=context)
        self.alive: dict[str, bool] = {}

    def _channel(self, topic: str, schema_of: str):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fg.Channel(topic, schema=SCHEMAS[schema_of], context=self.context)
        return ch

    def draw(self, kind: str, name: str | None, batch: np.ndarray) -> None:
        """One stream's rows as one message each."""
        t_s = (batch["t_sensor_ns"].astype(np.int64) / 1e9).tolist()
        log_ns = batch["t_host_ns"].astype(np.int64).tolist()
        if kind == "raw":
            ch = self._channel("/raw", "raw")
            for t, ns, counts in zip(t_s, log_ns, batch["counts"].tolist()):
                ch.log({"t_sensor_s": t, **dict(zip(RAW_CHANNELS, counts))}, log_time=ns)
        elif kind == "calibrated":
            ch = self._channel("/calibrated", "calibrated")
            for t, ns, acc, gyro in zip(t_s, log_ns, batch["acc"].tolist(), batch["gyro"].tolist()):
                ch.log({"t_sensor_s": t, "acc": dict(zip(AXES, acc)), "gyro": dict(zip(AXES, gyro))}, log_time=ns)
        elif kind == "attitude":
            ch = self._channel(f"/attitude/{name}", "attitude")
            angles = np.degrees(np.stack([batch[a] for a in ("roll", "pitch", "axz", "ayz")], axis=1)).tolist()
            for t, ns, (roll, pitch, axz, ayz) in zip(t_s, log_ns, angles):
                ch.log({"t_sensor_s": t, "roll": roll, "pitch": pitch, "axz": axz, "ayz": ayz}, log_time=ns)
            self._transforms(name, batch["q"], batch["t_host_ns"])
        else:
            ch = self._channel("/truth", "truth")
            roll, pitch = frames.roll_pitch_from_up(batch["up"])
            for t, ns, r, p in zip(t_s, log_ns, np.degrees(roll).tolist(), np.degrees(pitch).tolist()):
                ch.log({"t_sensor_s": t, "roll": r, "pitch": p}, log_time=ns)
            self._transforms("truth", batch["q"], batch["t_host_ns"])

    def _transforms(self, child: str, q_wxyz: np.ndarray, t_host_ns: np.ndarray) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

        for (w, x, y, z), ns in zip(np.asarray(q_wxyz, float).tolist(), t_host_ns.astype(np.int64).tolist()):
            self._tf.log(FrameTransform(timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                                        parent_frame_id=WORLD, child_frame_id=child, translation=Vector3(),
                                        rotation=Quaternion(x=x, y=y, z=z, w=w)), log_time=ns)

    def _line(self, service: str, text: str, level: str, t_ns: int) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        lv = {"DEBUG": LogLevel.Debug, "INFO": LogLevel.Info, "WARN": LogLevel.Warning,
              "ERROR": LogLevel.Error}[level]
        self._log.log(Log(timestamp=Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000), level=lv,
                          message=text, name=service), log_time=t_ns)

    def status(self, service: str, report: dict) -> None:
        """One JSON status report: a log line, and the report itself on /status/<service>."""
        t_ns = report.get("time_ns") if isinstance(report.get("time_ns"), int) else time.time_ns()
        state = str(report.get("state", "?"))
        level = {"running": "INFO", "starting": "DEBUG"}.get(state, "WARN")
        if any(k.startswith("dropped_") and v for k, v in (report.get("counters") or {}).items()):
            level = "WARN" if level == "INFO" else level
        self._line(service, format_status(report), level, t_ns)
        self._channel(f"/status/{service}", "status").log(report, log_time=t_ns)

    def liveliness(self, service: str, alive: bool, t_ns: int) -> None:
        """A service's liveliness token came or went at t_ns (ns since the Unix epoch): one log line."""
        self.alive[service] = alive
        text, level = (f"{service} alive: its liveliness token is declared", "INFO") if alive \
            else (f"{service} gone: its liveliness token is withdrawn", "WARN")
        self._line(service, text, level, t_ns)
