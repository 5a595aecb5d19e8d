"""ROS 2 sensor_msgs/msg/Imu in CDR, built for whole batches at once (docs/recording.md).

The layout of an Imu message is fixed once its frame_id is, so a batch of samples becomes one
numpy structured array whose rows are the serialised messages: no per-message Python.
"""

import functools

import numpy as np

IMU = "sensor_msgs/msg/Imu"
# The definition as rosbag2 stores it: the message, then each type it uses.
_SEP = "\n" + "=" * 80 + "\n"
IMU_MSGDEF = _SEP.join([
    "std_msgs/Header header\n\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n\n"
    "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n\n"
    "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance",
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id",
    "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec",
    "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
])
CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little-endian
UNKNOWN = -1.0  # a covariance whose first element is -1: that field is not provided (REP-145)


@functools.lru_cache(maxsize=64)
def imu_dtype(frame_id: str) -> np.dtype:
    """The CDR layout of one Imu message with this frame_id (offsets after the 4-byte encapsulation)."""
    name = frame_id.encode() + b"\0"
    body = 12 + len(name)  # sec, nanosec, string length, then the string and its NUL
    start = body + (-body) % 8  # the float64s are aligned to 8 (CDR aligns from the encapsulation's end)
    return np.dtype({
        "names": ["encapsulation", "sec", "nanosec", "frame_len", "frame_id", "orientation", "orientation_cov",
                  "angular_velocity", "angular_velocity_cov", "linear_acceleration", "linear_acceleration_cov"],
        "formats": ["S4", "<i4", "<u4", "<u4", f"S{len(name)}", ("<f8", 4), ("<f8", 9), ("<f8", 3), ("<f8", 9),
                    ("<f8", 3), ("<f8", 9)],
        "offsets": [0, 4, 8, 12, 16, 4 + start, 4 + start + 32, 4 + start + 104, 4 + start + 128,
                    4 + start + 200, 4 + start + 224],
        "itemsize": 4 + start + 296,
    })


def encode_imu(frame_id: str, stamp_ns: np.ndarray, gyro=None, acc=None, q_wxyz=None) -> list[bytes]:
    """One CDR Imu message per sample: stamp ns (n,), gyro rad/s (n, 3), acc m/s² (n, 3), q w,x,y,z (n, 4).

    A field given as None is marked unknown (its covariance starts with -1) and left zero.
    """
    rows = imu_rows(frame_id, stamp_ns, gyro, acc, q_wxyz)
    raw, size = rows.tobytes(), rows.dtype.itemsize
    return [raw[i:i + size] for i in range(0, len(rows) * size, size)]


def imu_rows(frame_id: str, stamp_ns: np.ndarray, gyro=None, acc=None, q_wxyz=None) -> np.ndarray:
    """The messages of encode_imu() as the rows of one structured array (each row one message's bytes)."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    n = len(stamp_ns)
    out = np.zeros(n, dtype=imu_dtype(frame_id))
    out["encapsulation"] = CDR_LE
    out["sec"], out["nanosec"] = np.divmod(stamp_ns, 1_000_000_000)
    out["frame_len"] = len(frame_id.encode()) + 1
    out["frame_id"] = frame_id.encode()
    for field, value in (("orientation", None if q_wxyz is None else np.asarray(q_wxyz)[:, [1, 2, 3, 0]]),
                         ("angular_velocity", gyro), ("linear_acceleration", acc)):
        if value is None:
            out[f"{field}_cov"][:, 0] = UNKNOWN
        else:
            out[field] = value
    return out
