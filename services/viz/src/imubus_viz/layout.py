"""The default rerun layout (blueprint) of the viz service, as code."""

from collections.abc import Iterable

import rerun.blueprint as rrb

from .to_rerun import ACC, ATTITUDE, CALIBRATED, GYRO, RAW, STATUS, TRUTH

DEFAULT_WINDOW_S = 10.0
TIMELINES = ("sensor_time", "host_time")


def scrolling(window_s: float) -> list[rrb.VisibleTimeRange]:
    """The last window_s seconds before the time cursor, on either timeline: a plot's work stays the same
    however long the run (the cursor follows the live edge)."""
    return [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
                                 end=rrb.TimeRangeBoundary.cursor_relative()) for t in TIMELINES]


# Every 3D view looks at the boxes from the same place, far enough to hold a whole box at any attitude
# (the viewer's own choice frames the scene's bounds, and a box then fills the view edge to edge).
EYE = dict(position=(1.4, -1.8, 1.1), look_target=(0.0, 0.0, 0.0), eye_up=(0.0, 0.0, 1.0))


def _pose_contents(streams: Iterable[str]) -> list[str]:
    return [f"/{p}/pose/**" for p in streams]


def blueprint(algorithms: Iterable[str] = (), has_truth: bool = False,
              window_s: float = DEFAULT_WINDOW_S) -> rrb.Blueprint:
    """The default layout for the attitude streams seen so far (and the truth, when present); plots show
    the last window_s seconds."""
    algorithms = sorted(set(algorithms))

    def TimeSeriesView(**kw):  # noqa: N802 (stands for rerun's, with the scrolling window)
        return rrb.TimeSeriesView(time_ranges=scrolling(window_s), **kw)

    def Spatial3DView(**kw):  # noqa: N802 (stands for rerun's, with the common eye)
        return rrb.Spatial3DView(origin="/", eye_controls=rrb.EyeControls3D(**EYE), **kw)

    truth = [TRUTH] if has_truth else []
    # One 3D view with every box overlaid, then one per stream side by side (truth drawn in each).
    scenes = [Spatial3DView(name="all attitudes",
                                contents=_pose_contents([f"{ATTITUDE}/{a}" for a in algorithms] + truth)
                                or [f"/{ATTITUDE}/**", f"/{TRUTH}/**"])]
    scenes += [Spatial3DView(name=a, contents=_pose_contents([f"{ATTITUDE}/{a}"] + truth))
               for a in algorithms]
    if has_truth:
        scenes.append(Spatial3DView(name="truth", contents=_pose_contents(truth)))
    angles = [TimeSeriesView(name=f"{a} angles (deg)", origin=f"/{ATTITUDE}/{a}/angles") for a in algorithms]
    if has_truth:
        angles.append(TimeSeriesView(name="truth angles (deg)", origin=f"/{TRUTH}/angles"))
    if not angles:
        angles = [TimeSeriesView(name="attitude angles (deg)", origin=f"/{ATTITUDE}")]
    signals = rrb.Vertical(
        TimeSeriesView(name="raw counts", origin=f"/{RAW}"),
        TimeSeriesView(name="accelerometer (m/s²)", origin=f"/{CALIBRATED}/{ACC}"),
        TimeSeriesView(name="gyroscope (rad/s)", origin=f"/{CALIBRATED}/{GYRO}"),
        name="sensor",
    )
    health = rrb.Vertical(
        rrb.TextLogView(name="service status", origin=f"/{STATUS}"),
        TimeSeriesView(name="latency (ms)", origin=f"/{STATUS}"),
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
