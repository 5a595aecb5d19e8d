"""A fusion service outside imubus, on imubus_contract and eclipse-zenoh alone: calibrated in, attitude out.

A complementary filter on the up vector: the gyro turns it, the accelerometer pulls it back with
time constant --tau. --break violates the contract on purpose, to see `imubus check` catch it.
"""

import numpy as np
from imubus_contract import codec, frames, keys, messages as m
from imubus_contract.service import Service, make_parser, positive_float

PASSED_ON = m.GAP | m.RESTART | m.ZERO_RATE_UNCALIBRATED | m.ACC_SATURATED | m.GYRO_SATURATED | m.GYRO_Z_ABSENT
BREAKS = {"repeat-seq": 10, "non-unit-q": 20, "nan": 30, "unknown-flags": 40}  # each spoils seq % 50 == its value


class Complementary:
    """The unit up vector in the sensor frame, from gyro (rad/s) and accelerometer (m/s²), time constant tau (s)."""

    def __init__(self, tau_s: float):
        self.tau_s, self.up, self.t_ns = tau_s, None, 0

    def step(self, t_ns: int, acc: np.ndarray, gyro: np.ndarray, flags: int) -> tuple[np.ndarray, int]:
        """One sample: the new up vector and the filter's own flags."""
        dt, norm, self.t_ns = (t_ns - self.t_ns) * 1e-9, np.linalg.norm(acc), t_ns
        acc_ok = np.isfinite(norm) and norm > 1e-6 and not flags & m.ACC_SATURATED
        gyro_ok = np.all(np.isfinite(gyro)) and not flags & m.GYRO_SATURATED
        if self.up is None or flags & m.RESTART or not 0 <= dt <= 1.0:  # (re)start: time the gyro cannot bridge
            self.up = acc / norm if acc_ok else None
            return (self.up, m.GYRO_SKIPPED) if acc_ok else (np.array([0.0, 0, 1]), m.INPUT_REJECTED | m.ACC_IGNORED)
        # Up is fixed in the earth frame, so in the sensor frame it turns as d(up)/dt = up x omega.
        up = self.up + np.cross(self.up, gyro) * dt if gyro_ok else self.up
        up = up + dt / (self.tau_s + dt) * (acc / norm - up) if acc_ok else up
        self.up = up / np.linalg.norm(up)
        return self.up, (0 if gyro_ok else m.GYRO_SKIPPED) | (0 if acc_ok else m.ACC_IGNORED)


def attitude(batch: np.ndarray, ups: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """ATTITUDE records: seq and times copied, q (yaw zero), rest and the angles the contract derives from rest."""
    out = m.empty(m.Kind.ATTITUDE, len(batch))
    for name in ("seq", "t_sensor_ns", "t_host_ns"):
        out[name] = batch[name]
    out["flags"] = flags | (batch["flags"] & PASSED_ON)
    out["q"], out["rest"] = frames.quat_from_up(ups), ups
    out["axz"], out["ayz"] = np.arctan2(ups[:, 0], ups[:, 2]), np.arctan2(ups[:, 1], ups[:, 2])
    out["axr"], out["ayr"], out["azr"] = (np.arccos(np.clip(ups[:, i], -1, 1)) for i in range(3))
    out["roll"], out["pitch"] = frames.roll_pitch_from_up(ups)
    return out


def spoil(out: np.ndarray, breaks: set[str]) -> None:
    """The asked-for violations: a repeated seq, a non-unit q, a NaN roll, an undocumented flag bit."""
    at = {name: (out["seq"] % 50 == offset) & (name in breaks) for name, offset in BREAKS.items()}
    out["seq"][at["repeat-seq"]] -= 1
    out["q"][at["non-unit-q"]] *= 1.5
    out["roll"][at["nan"]] = np.nan
    out["flags"][at["unknown-flags"]] |= 1 << 20


def main(argv=None) -> int:
    p = make_parser("external", "A complementary filter as an external fusion service.")
    p.prog = "external_fuse.py"
    p.add_argument("--name", type=lambda s: keys.check_name(s, "name"), default="external",
                   help="the stream's and the service's name: imu/<device>/attitude/<name>")
    p.add_argument("--tau", type=positive_float, default=0.5, metavar="SECONDS", help="the accelerometer's time constant")
    p.add_argument("--break", dest="breaks", default="", metavar="A,B", help=f"violate the contract: {', '.join(BREAKS)}")
    args = p.parse_args(argv)
    breaks = set(filter(None, args.breaks.split(",")))
    if breaks - BREAKS.keys():
        return p.fail(f"--break takes {', '.join(BREAKS)}, not {', '.join(sorted(breaks - BREAKS.keys()))}")
    with Service(args.name, args) as svc:
        f, pub = Complementary(args.tau), svc.session.declare_publisher(keys.attitude(svc.device, args.name))

        def on_calibrated(sample) -> None:
            try:
                _, batch = codec.decode(codec.payload_of(sample), expected=m.Kind.CALIBRATED)
            except codec.CodecError as e:
                return svc.drop("decode", str(e))
            ups, flags = zip(*(f.step(int(s["t_sensor_ns"]), s["acc"], s["gyro"], int(s["flags"])) for s in batch))
            out = attitude(batch, np.array(ups).reshape(-1, 3), np.array(flags, np.uint32))
            out["flags"][:1] |= 0 if svc.counters["samples_out"] else m.RESTART  # this stream begins here
            spoil(out, breaks)
            pub.put(codec.encode(m.Kind.ATTITUDE, out))
            svc.observe_latency(batch["t_host_ns"])
            svc.count("samples_in", len(batch))
            svc.count("samples_out", len(out))

        sub = svc.session.declare_subscriber(keys.calibrated(svc.device), on_calibrated)
        svc.wait()
        sub.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
