"""The default rerun layout (blueprint) of the viz service, as code."""

from collections.abc import Iterable

import rerun.blueprint as rrb

from .to_rerun import ACC, ATTITUDE, CALIBRATED, GYRO, RAW, STATUS, TRUTH


def _pose_contents(streams: Iterable[str]) -> list[str]:
    return [f"/{p}/pose/**" for p in streams]


def blueprint(algorithms: Iterable[str] = (), has_truth: bool = False) -> rrb.Blueprint:
    """The default layout for the attitude streams seen so far (and the truth, when present)."""
    algorithms = sorted(set(algorithms))
    truth = [TRUTH] if has_truth else []
    # One 3D view with every box overlaid, then one per stream side by side (truth drawn in each).
    scenes = [rrb.Spatial3DView(name="all attitudes", origin="/",
                                contents=_pose_contents([f"{ATTITUDE}/{a}" for a in algorithms] + truth)
                                or [f"/{ATTITUDE}/**", f"/{TRUTH}/**"])]
    scenes += [rrb.Spatial3DView(name=a, origin="/", contents=_pose_contents([f"{ATTITUDE}/{a}"] + truth))
               for a in algorithms]
    if has_truth:
        scenes.append(rrb.Spatial3DView(name="truth", origin="/", contents=_pose_contents(truth)))
    angles = [rrb.TimeSeriesView(name=f"{a} angles (deg)", origin=f"/{ATTITUDE}/{a}/angles") for a in algorithms]
    if has_truth:
        angles.append(rrb.TimeSeriesView(name="truth angles (deg)", origin=f"/{TRUTH}/angles"))
    if not angles:
        angles = [rrb.TimeSeriesView(name="attitude angles (deg)", origin=f"/{ATTITUDE}")]
    signals = rrb.Vertical(
        rrb.TimeSeriesView(name="raw counts", origin=f"/{RAW}"),
        rrb.TimeSeriesView(name="accelerometer (m/s²)", origin=f"/{CALIBRATED}/{ACC}"),
        rrb.TimeSeriesView(name="gyroscope (rad/s)", origin=f"/{CALIBRATED}/{GYRO}"),
        name="sensor",
    )
    health = rrb.Vertical(
        rrb.TextLogView(name="service status", origin=f"/{STATUS}"),
        rrb.TimeSeriesView(name="latency (ms)", origin=f"/{STATUS}"),
        name="health",
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Grid(*scenes, name="attitude 3D"), rrb.Tabs(*angles, name="angles"), row_shares=[3, 2]),
            rrb.Vertical(signals, health, row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sensor_time"),
        collapse_panels=False,
    )
