"""The seed's filter on real BROAD recordings: inclination RMSE during motion near the published figures."""

from pathlib import Path

import numpy as np
import pytest

from imubus_contract import csvio, frames
from imubus_fuse import attitude, filters

BROAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
# RMSE (deg) of the inclination error during `moving` rows, the seed's filter at wGyro = 10 (README there).
PUBLISHED = {
    "02_undisturbed_slow_rotation_B.csv": 3.0,
    "07_undisturbed_fast_rotation_B.csv": 16.1,
    "15_undisturbed_fast_translation_A.csv": 61.0,
    "25_disturbed_tapping_B.csv": 10.4,
}
COLUMNS = ["t", "ax", "ay", "az", "gx", "gy", "gz", "qw", "qx", "qy", "qz", "moving"]


def inclination_rmse_deg(path: Path) -> float:
    d = csvio.read_columns(path, COLUMNS)
    f = filters.create("starlino", ["w_gyro=10"])
    res = attitude.run(f, d["t"], np.column_stack([d["gx"], d["gy"], d["gz"]]),
                       np.column_stack([d["ax"], d["ay"], d["az"]]))
    q = np.column_stack([d["qw"], d["qx"], d["qy"], d["qz"]])
    scored = (d["moving"] == 1) & np.all(np.isfinite(q), axis=1)
    err = frames.angle_between(res.up[scored], frames.up_from_quat(q[scored]))
    return float(np.degrees(np.sqrt(np.mean(err ** 2))))


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_inclination_rmse_matches_the_published_figure(name):
    path = BROAD / name
    if not path.exists():
        pytest.skip(f"{path} is not available")
    rmse = inclination_rmse_deg(path)
    assert rmse == pytest.approx(PUBLISHED[name], rel=0.05), f"{name}: {rmse:.2f} deg"
