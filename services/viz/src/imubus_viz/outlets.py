"""Where decoded streams go: each outlet (live viewer, .rrd file, Foxglove) has its own rate and gathering period.

An outlet gathers the batches of each stream for gather_s seconds, reduces them to its rate
(display.envelope) and hands them to its drawer in one call per stream: a viewer's cost, and a file's
size, are per call. At a reduced rate the last, still open bucket of each stream waits for the next
flush, so a bucket that straddles two flushes is still one bucket.
"""

import numpy as np

from . import display

LIVE_GATHER_S = 0.5  # the live view: two updates a second, each stream one chunk per update (a viewer's cost is per chunk)
FILE_GATHER_S = 2.0  # the .rrd: few, large chunks (rrd stats calls them optimized); a crash loses at most this


class RerunDrawer:
    """Draws streams into one rerun recording (RerunMapper), extending its layout as new streams appear."""

    def __init__(self, rec, window_s: float):
        from . import layout
        from .to_rerun import RerunMapper

        self.rec, self._layout, self.window_s = rec, layout, window_s
        self.mapper = RerunMapper(rec)

    def draw(self, kind: str, name: str | None, batch: np.ndarray) -> None:
        """One stream's rows (unusable ones already taken out by the dispatcher, display.drawable)."""
        m = self.mapper
        before = (len(m.algorithms), m.has_truth)
        if kind == "raw":
            m.raw(batch)
        elif kind == "calibrated":
            m.calibrated(batch)
        elif kind == "attitude":
            m.attitude(name, batch)
        else:
            m.truth(batch)
        if (len(m.algorithms), m.has_truth) != before:
            # A new stream: extend the layout with its views.
            self.rec.send_blueprint(self._layout.blueprint(m.algorithms, m.has_truth, self.window_s))

    def status(self, service: str, report: dict) -> None:
        """One JSON status report of a service."""
        self.mapper.status(service, report)

    def liveliness(self, service: str, alive: bool, t_ns: int) -> None:
        """A service's liveliness token came or went at t_ns (ns since the Unix epoch)."""
        self.mapper.liveliness(service, alive, t_ns)


class Outlet:
    """A drawer fed at rate_hz (0: every sample), gathered for gather_s seconds between flushes."""

    def __init__(self, name: str, drawer, rate_hz: float = 0.0, gather_s: float = LIVE_GATHER_S):
        self.name, self.drawer, self.rate_hz, self.gather_s = name, drawer, rate_hz, gather_s
        self._pending: dict[tuple[str, str | None], list[np.ndarray]] = {}

    def add(self, kind: str, name: str | None, batch: np.ndarray) -> None:
        """Queue one decoded batch of a stream until the next flush."""
        self._pending.setdefault((kind, name), []).append(batch)

    def take(self, final: bool = False):
        """[(kind, name, rows reduced to the rate)] of every stream, keeping each open bucket unless final."""
        out = []
        pending, self._pending = self._pending, {}
        for (kind, name), batches in pending.items():
            batch = np.concatenate(batches) if len(batches) > 1 else batches[0]  # a few large batches
            if self.rate_hz and not final:
                batch, open_bucket = display.split_complete(batch, self.rate_hz)
                if len(open_bucket):
                    self._pending[(kind, name)] = [open_bucket]
            if len(batch):
                out.append((kind, name, display.envelope(batch, kind, self.rate_hz)))
        return out
