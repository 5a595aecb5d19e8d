"""Key expressions of the imubus topic tree (see docs/contract.md)."""

import re

ROOT = "imu"
ALL = "imu/**"
ANY = "*"  # as a device, algorithm or service name: a selector matching every one
_NAME = re.compile(r"^([A-Za-z0-9_.-]+|\*)$")


def check_name(name: str, what: str = "name") -> str:
    """Return name if it is one key chunk (or the wildcard ANY); raise ValueError otherwise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"invalid {what} {name!r}: use letters, digits, '_', '-' or '.'")
    return name


def raw(device: str) -> str:
    """Raw ADC counts as acquired."""
    return f"{ROOT}/{check_name(device, 'device')}/raw"


def calibrated(device: str) -> str:
    """Calibrated samples in SI units."""
    return f"{ROOT}/{check_name(device, 'device')}/calibrated"


def attitude(device: str, algorithm: str) -> str:
    """Attitude estimated by one fusion algorithm."""
    return f"{ROOT}/{check_name(device, 'device')}/attitude/{check_name(algorithm, 'algorithm')}"


def truth(device: str) -> str:
    """Ground truth published by a simulator or a recording."""
    return f"{ROOT}/{check_name(device, 'device')}/truth"


def status(device: str, service: str) -> str:
    """Low-rate JSON health report of one service."""
    return f"{ROOT}/{check_name(device, 'device')}/status/{check_name(service, 'service')}"


def alive(device: str, service: str) -> str:
    """Liveliness token of one running service."""
    return f"{ROOT}/{check_name(device, 'device')}/alive/{check_name(service, 'service')}"


def calibration(device: str) -> str:
    """Queryable: the calibration in force (JSON reply)."""
    return f"{ROOT}/{check_name(device, 'device')}/calibration"


def calibration_zero_rate(device: str) -> str:
    """Queryable: start a new gyro zero-rate measurement (JSON reply)."""
    return f"{calibration(device)}/zero_rate"


def parse(key: str) -> tuple[str, str, str | None]:
    """Split 'imu/<device>/<kind>[/<name>]' into (device, kind, name); ValueError if not ours."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT or len(parts) > 4:
        raise ValueError(f"not an imubus key: {key!r}")
    return parts[1], parts[2], parts[3] if len(parts) == 4 else None
