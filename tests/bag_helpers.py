"""Writing ROS 2 bags in tests, as `ros2 bag record` would, with mcap-ros2-support."""

import csv
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer

from imubus_contract import ros2

POSE_MSGDEF = "\n".join([
    "std_msgs/Header header", "geometry_msgs/Pose pose",
    "=" * 80, "MSG: std_msgs/Header", "builtin_interfaces/Time stamp", "string frame_id",
    "=" * 80, "MSG: builtin_interfaces/Time", "int32 sec", "uint32 nanosec",
    "=" * 80, "MSG: geometry_msgs/Pose", "geometry_msgs/Point position", "geometry_msgs/Quaternion orientation",
    "=" * 80, "MSG: geometry_msgs/Point", "float64 x", "float64 y", "float64 z",
    "=" * 80, "MSG: geometry_msgs/Quaternion", "float64 x 0", "float64 y 0", "float64 z 0", "float64 w 1",
])
QUATERNION_MSGDEF = "\n".join([
    "std_msgs/Header header", "geometry_msgs/Quaternion quaternion",
    "=" * 80, "MSG: std_msgs/Header", "builtin_interfaces/Time stamp", "string frame_id",
    "=" * 80, "MSG: builtin_interfaces/Time", "int32 sec", "uint32 nanosec",
    "=" * 80, "MSG: geometry_msgs/Quaternion", "float64 x 0", "float64 y 0", "float64 z 0", "float64 w 1",
])
STRING_MSGDEF = "string data"
STAMP_T0 = 1_765_526_400_000_000_000  # the robot's clock at a trial's t = 0, ns (a stamp of 0 means unset)


def _header(stamp_ns: int, frame: str) -> dict:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}


def imu_message(stamp_ns: int, gyro, acc, frame: str = "imu_link", no_gyro=False, no_acc=False) -> dict:
    """A sensor_msgs/msg/Imu as a dict for the writer; no orientation (covariance -1), as IMU drivers do."""
    return {"header": _header(stamp_ns, frame),
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}, "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": dict(zip("xyz", map(float, gyro))),
            "angular_velocity_covariance": [-1.0 if no_gyro else 0.0] + [0.0] * 8,
            "linear_acceleration": dict(zip("xyz", map(float, acc))),
            "linear_acceleration_covariance": [-1.0 if no_acc else 0.0] + [0.0] * 8}


def pose_message(stamp_ns: int, q_wxyz, frame: str = "world") -> dict:
    """A geometry_msgs/msg/PoseStamped with orientation q (w, x, y, z)."""
    w, x, y, z = map(float, q_wxyz)
    return {"header": _header(stamp_ns, frame), "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                                         "orientation": {"x": x, "y": y, "z": z, "w": w}}}


def quaternion_message(stamp_ns: int, q_wxyz, frame: str = "world") -> dict:
    """A geometry_msgs/msg/QuaternionStamped."""
    w, x, y, z = map(float, q_wxyz)
    return {"header": _header(stamp_ns, frame), "quaternion": {"x": x, "y": y, "z": z, "w": w}}


class Bag:
    """A ROS 2 bag in MCAP being written: register types once, then write messages by topic."""

    def __init__(self, path, chunk_size: int = 1024 * 1024):
        self.path = Path(path)
        self._file = self.path.open("wb")
        self.writer = Writer(self._file, chunk_size=chunk_size)
        self.schemas = {}
        self.sequence = 0

    def schema(self, name: str):
        defs = {ros2.IMU: ros2.IMU_MSGDEF, "geometry_msgs/msg/PoseStamped": POSE_MSGDEF,
                "geometry_msgs/msg/QuaternionStamped": QUATERNION_MSGDEF, "std_msgs/msg/String": STRING_MSGDEF}
        if name not in self.schemas:
            self.schemas[name] = self.writer.register_msgdef(name, defs[name])
        return self.schemas[name]

    def write(self, topic: str, type_name: str, message: dict, log_time_ns: int) -> None:
        self.writer.write_message(topic, self.schema(type_name), message, log_time=log_time_ns,
                                  publish_time=log_time_ns, sequence=self.sequence)
        self.sequence += 1

    def close(self) -> None:
        self.writer.finish()
        self._file.close()


def write_imu_bag(path, t_ns, gyro, acc, truth_q=None, imu_topic="/imu/data", truth_topic="/mocap/pose",
                  truth_type="geometry_msgs/msg/PoseStamped", chunk_size: int = 1024 * 1024) -> Path:
    """A bag with one Imu message per sample (stamps t_ns) and, where truth_q is finite, a truth message."""
    bag = Bag(path, chunk_size)
    make = pose_message if truth_type.endswith("PoseStamped") else quaternion_message
    for i, t in enumerate(np.asarray(t_ns).tolist()):
        log = t + 1_000_000  # received a millisecond after the stamp
        bag.write(imu_topic, ros2.IMU, imu_message(t, gyro[i], acc[i]), log)
        if truth_q is not None and np.all(np.isfinite(truth_q[i])):
            bag.write(truth_topic, truth_type, make(t, truth_q[i]), log)
    bag.close()
    return Path(path)


def read_broad_csv(path, rows: int | None = None) -> dict:
    """A BROAD CSV's columns as arrays (t s, ax..gz, qw..qz, moving), its first `rows` rows if given."""
    with Path(path).open(newline="") as f:
        reader = csv.reader(f)
        names = next(reader)
        data = []
        for i, row in enumerate(reader):
            if rows is not None and i >= rows:
                break
            data.append([float(v) for v in row])
    a = np.array(data)
    return {n: a[:, k] for k, n in enumerate(names)}


def broad_bag(csv_path, bag_path, rows: int | None = None) -> tuple[Path, dict]:
    """A ROS 2 bag of a BROAD trial: Imu on /imu/data, the optical truth as PoseStamped on /mocap/pose."""
    d = read_broad_csv(csv_path, rows)
    t_ns = STAMP_T0 + np.round(d["t"] * 1e9).astype(np.int64)
    gyro = np.column_stack([d["gx"], d["gy"], d["gz"]])
    acc = np.column_stack([d["ax"], d["ay"], d["az"]])
    q = np.column_stack([d["qw"], d["qx"], d["qy"], d["qz"]])
    return write_imu_bag(bag_path, t_ns, gyro, acc, q), d
