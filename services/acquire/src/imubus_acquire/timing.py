"""Sample timing for a serial IMU: unwrapped device time, losses, and the host-clock time of each sample.

A Timeline takes, per sample, the device time and sequence number as the device sent them (either
may be absent) and the host time the bytes arrived. It returns a Stamp: t_sensor_ns, the device's
own timeline (unwrapped device time, or an evenly spaced one when the device sends no time), and
t_host_ns, that timeline mapped onto the host clock as host ≈ offset + (1 + drift)·t_sensor.

The mapping is fitted to the LOWER envelope of (arrival - t_sensor): a USB serial link delivers
samples in bursts, so an arrival is the emission plus a constant plus a delay that is never
negative, and the samples that arrive soonest after their emission show the constant. The envelope
is the supporting line of the lower convex hull of per-window minima over the last HORIZON_NS that
passes under their centre (the least-area line below all of them), so it is never above a sample it
has seen: t_host_ns is never later than the sample's own arrival. Samples held back by a stall and
delivered late (a backlog, each window of it less late than the last) are left out of the fit: they
only say the offset is lower, so they keep the times the line gives them, whatever the backlog's size.

Without device time the arrivals are all there is. The link is first in, first out, so a sample that
came with `queued` more in the same read was due `queued` periods before the read's arrival: a
backlog flushed at once is placed back over the stall that held it, the last of it at the arrival.
The even timeline may run ahead of when samples were due only by BURST_NS, plus MAX_DRIFT of the
time that passes (a rate not yet fitted); a read holding more samples than the time since the last
one can, a burst, loses its oldest until the rest fit, and the first one kept is flagged a gap and
placed at its due time. So t_sensor_ns keeps to the wall clock and t_host_ns to the arrivals, however
many samples a flushed buffer holds; only the samples no elapsed time accounts for are dropped.

Dropped samples return None and count their reason in `errors`; so do the events that flag a gap:
  duplicate_seq     the same sequence number again (dropped)
  out_of_order_seq  the sequence number stepped back a little (dropped)
  time_backwards    device time stepped back a little, or did not move without a new seq (dropped)
  time_jump         device time or seq jumped (device restart, > JUMP_NS forward not matching the
                    host clock, or a reconnect that does not continue): a new segment starts
  seq_gap           the sequence number skipped samples (lost = how many)
  time_gap          device time skipped more than 1.5 periods, no seq to count (lost estimated)
  silence           neither time nor seq, and no sample due for SILENCE_PERIODS periods (>= SILENCE_MIN_NS)
                    before a short read, or a backlog that left the timeline that far behind
  burst             without device time, more samples came than the time since the last one holds:
                    the oldest were dropped, and the next one kept is flagged a gap
  burst_dropped     the samples so dropped
A new segment continues t_sensor_ns one period after the last sample (it stays monotonic) and
re-fits the offset, keeping the drift.
"""

from collections import Counter, deque
from dataclasses import dataclass

WINDOW_NS = 500_000_000  # one lower-envelope point (the minimum) per this much t_sensor
HORIZON_NS = 60_000_000_000  # the envelope is fitted over the window minima of the last minute
MIN_SPAN_NS = 4_000_000_000  # fit a drift only over at least this span; before, offset only
MAX_DRIFT = 0.05  # |drift| above 5 % is no clock (without device time it absorbs a wrong rate)
SLEW = 200e-6  # a re-fit moves the mapped times by at most 0.2 ms per second (so by 1 µs per 5 ms sample)
SLEW_UP_TO_NS = 5_000_000  # ... unless it moves them by more than this: then at once
STEP_DOWN_NS = 10_000_000  # a sample this far below the envelope: the host clock stepped, re-fit
STEP_UP_NS = 20_000_000  # the last STEP_UP_WINDOWS minima all this far above: the offset stepped up
STEP_UP_WINDOWS = 4
JUMP_NS = 1_000_000_000  # a forward device-time jump beyond this must match the host clock
BACK_SMALL_NS = 100_000_000  # device time back by more than this (not a wrap): the device restarted
SEQ_BACK_SMALL = 64  # seq back by more than this: the device restarted
DROP_STREAK = 3  # this many consecutive backward samples: the device restarted after all
CONTINUE_TOL_NS = 200_000_000  # a jump matches the host clock within this (+ CONTINUE_TOL_FRACTION)
CONTINUE_TOL_FRACTION = 0.02
SILENCE_PERIODS = 5
SILENCE_MIN_NS = 100_000_000  # shorter pauses are ordinary USB stalls, with the samples held back
BURST_NS = 100_000_000  # without device time, the timeline runs ahead of the arrivals by at most this
BOOT_DELTAS = 5  # the median of the first deltas bootstraps the device period
RATE_SPAN_NS = 30_000_000_000  # the period estimate forgets by halves beyond this span
WARMUP_NS = 2_000_000_000  # without time or a nominal rate, the period is fixed after this long
DEFAULT_PERIOD_NS = 10_000_000.0  # the period assumed before any arrival says otherwise


@dataclass(frozen=True, slots=True)
class Stamp:
    """The times of one accepted sample (ns) and whether samples were missing before it."""

    t_sensor_ns: int  # device timeline, ns since the first sample, monotonic
    t_host_ns: int  # the sample's time on the host clock, never after its arrival
    gap: bool  # samples were lost or time jumped just before this one
    lost: int  # how many samples are missing before this one (0 when unknown)


def _lower_hull_line(points: list[tuple[float, float]]) -> tuple[float, float] | None:
    """The line (a, d), y = a + d·x, below all points that minimises the area above it, or None."""
    hull: list[tuple[float, float]] = []
    for p in points:  # points are sorted by x
        while len(hull) >= 2:
            (ox, oy), (ax, ay) = hull[-2], hull[-1]
            if (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) > 0:
                break
            hull.pop()
        hull.append(p)
    if len(hull) < 2:
        return None
    centre = sum(p[0] for p in points) / len(points)
    for (x0, y0), (x1, y1) in zip(hull, hull[1:]):
        if x1 >= centre:
            break
    d = (y1 - y0) / (x1 - x0)
    return y0 - d * x0, d


class _Envelope:
    """Lower envelope y ≈ a + d·x of (x = t_sensor ns, y = arrival - t_sensor, relative ns).

    (a, d) is the line in use; a re-fit sets the slope at once but moves the offset towards the new
    fit at most SLEW per ns of x (unless the fit moved by more than SLEW_UP_TO_NS), so the mapped
    times stay smooth. A point below the line lowers it at once.
    """

    def __init__(self):
        self.minima: deque[tuple[float, float]] = deque()  # (x, y) of each closed window's minimum
        self.a: float | None = None  # None: no point yet in this segment
        self.d = 0.0
        self.sloped = False  # d comes from a fit (otherwise it is a prior)
        self._fit_a = 0.0  # the fitted offset that a is moving towards (same slope d)
        self._x = 0  # the last point's x
        self._window_end = 0
        self._cur: tuple[float, float] | None = None  # the current window's minimum
        self._held: tuple[float, float] | None = None  # a late window's minimum not filed (yet)
        self._late: float | None = None  # how far the last closed window was above the line, if late

    def rebase(self, keep_at: float | None = None, drift: float | None = None) -> None:
        """Forget the points; keep the drift (or set it), and keep the line's value at keep_at if given."""
        level = None if keep_at is None or self.a is None else self.a + self.d * keep_at
        if drift is not None:
            self.d = drift
        self.minima.clear()
        self._cur = self._held = self._late = None
        self.a = None if level is None else level - self.d * keep_at
        self._fit_a = self.a

    def add(self, x: int, y: float) -> None:
        """Take one sample's point; the line never stays above it."""
        if self._cur is not None and x >= self._window_end:
            self._close(x)  # before lowering the line to this point: the re-fit may raise it
            self._cur = None
        if self.a is None:
            self.a = self._fit_a = y - self.d * x
        else:
            step = SLEW * (x - self._x)
            gap = self._fit_a - self.a
            if abs(gap) > SLEW_UP_TO_NS:
                self.a = self._fit_a  # a step of the clock itself: follow it at once
            else:
                self.a += step if gap > step else -step if gap < -step else gap
            r = y - (self.a + self.d * x)
            if r < 0:
                if r < -STEP_DOWN_NS:  # the host clock stepped back: the old points no longer hold
                    self.minima.clear()
                    self._cur = None
                self.a += r
            r = y - (self._fit_a + self.d * x)
            if r < 0:
                self._fit_a += r
        self._x = x
        if self._cur is None:
            self._cur = (x, y)
            self._window_end = x + WINDOW_NS
        elif y < self._cur[1]:
            self._cur = (x, y)

    def _close(self, x: int) -> None:
        """File the current window's minimum and re-fit the line (x: the point about to be added)."""
        if not self._file(self._cur):
            return
        m = self.minima
        while len(m) > 1 and m[0][0] < m[-1][0] - HORIZON_NS:  # the last one filed stays, however old
            m.popleft()
        a, d = self._fit_a, self.d
        if len(m) >= STEP_UP_WINDOWS and all(y - (a + d * x) > STEP_UP_NS for x, y in list(m)[-STEP_UP_WINDOWS:]) \
                and not self._rising(a, d):
            for _ in range(len(m) - STEP_UP_WINDOWS):  # the offset stepped up: the older points are stale
                m.popleft()
        line = None
        if len(m) >= 3 and m[-1][0] - m[0][0] >= MIN_SPAN_NS:
            line = _lower_hull_line(list(m))
            if line is not None and abs(line[1]) > MAX_DRIFT:
                line = None
        if line is None:
            line = (min(y - d * x for x, y in m), d)
        else:
            self.sloped = True
        # The new slope applies at once, pivoting the line in use about the current x.
        self.a += (self.d - line[1]) * x
        self._fit_a, self.d = line

    def _rising(self, a: float, d: float) -> bool:
        """Do the last STEP_UP_WINDOWS minima rise above the line (a, d) as a clock slower than d would?

        Such a rise is a drift still to fit (an even timeline's period a little short, say), not a step:
        pruning for a step every few windows would keep the fit from ever spanning MIN_SPAN_NS.
        """
        (x0, y0), (x1, y1) = self.minima[-STEP_UP_WINDOWS], self.minima[-1]
        rise = (y1 - (a + d * x1)) - (y0 - (a + d * x0))
        return rise > STEP_UP_NS and rise <= MAX_DRIFT * (x1 - x0)

    def _file(self, point: tuple[float, float]) -> bool:
        """Add a window's minimum to the points the line is fitted to, unless a backlog is draining.

        A window more than STEP_UP_NS above the line, and by STEP_UP_NS less than the window before, is
        a held-back backlog arriving: such points only bound the offset from above and, once they filled
        the horizon, would re-fit the line to the backlog's lateness, so they are held out. A late window
        that is about as late as the one before, or later, is a step or a slow clock: it is filed, with
        the window held before it.
        """
        r = point[1] - (self._fit_a + self.d * point[0])
        if r <= STEP_UP_NS:
            self._held = self._late = None
            self.minima.append(point)
            return True
        draining = self._late is None or r < self._late - STEP_UP_NS
        self._late = r
        if draining:
            self._held = point  # the first late window waits for the next to say which it is
            return False
        if self._held is not None:
            self.minima.append(self._held)
            self._held = None
        self.minima.append(point)
        return True


class Timeline:
    """Per-sample timing of one device stream: unwrap, check, count losses, map onto the host clock."""

    def __init__(self, nominal_rate_hz: float | None = None, time_wrap_us: int | None = None,
                 seq_modulo: int | None = None):
        if nominal_rate_hz is not None and not (nominal_rate_hz > 0 and nominal_rate_hz < float("inf")):
            raise ValueError(f"nominal rate must be a positive number of Hz, got {nominal_rate_hz!r}")
        if time_wrap_us is not None and time_wrap_us < 2:
            raise ValueError(f"time wrap must be at least 2 µs, got {time_wrap_us!r}")
        if seq_modulo is not None and seq_modulo < 2:
            raise ValueError(f"seq modulo must be at least 2, got {seq_modulo!r}")
        self.nominal_rate_hz = nominal_rate_hz
        self.time_wrap_us = time_wrap_us
        self.seq_modulo = seq_modulo
        self.errors: Counter[str] = Counter()
        self.samples = 0  # accepted samples
        self.lost_total = 0  # samples missing, by seq or by time
        self.clamped = 0  # samples whose mapped time was after their arrival (set to the arrival)
        self._env = _Envelope()
        self._y_ref: int | None = None  # the envelope works on y - y_ref, small enough for floats
        self._nominal_ns = None if nominal_rate_hz is None else 1e9 / nominal_rate_hz
        # device-time period (device ns per sample)
        self._p_dev = self._nominal_ns
        self._boot: list[float] = []
        self._slots = 0.0
        self._span = 0.0
        # even timeline without device time: x = anchor_x + round((k - anchor_k)·period)
        self._p_seg = self._nominal_ns
        self._k = 0
        self._anchor_x = 0
        self._anchor_k = 0
        self._warm: list[tuple[float, float]] | None = None  # (k at a burst's end, arrival) while warming up
        self._warm_start: tuple[int, int] | None = None  # (k, arrival) at the end of the first burst
        # the last accepted sample
        self._started = False
        self._timed = False  # this segment has device time
        self._last_dev: int | None = None
        self._last_seq: int | None = None
        self._last_arrival = 0
        self._last_due = 0  # when the last sample was due: its arrival, or earlier in a read (see push)
        self._x = -1  # its t_sensor_ns
        self._x_dev = 0  # its device time on the t_sensor scale (before the strictly-increasing bump)
        self._last_host: int | None = None
        self._back_streak = 0
        self._reconnected = False
        self._read_ended = True  # the last sample was the last of its read
        self._lead = 0.0  # how far the even timeline was let run ahead of the due times lately, ns ...
        self._lead_at = 0  # ... as of this due time (it leaks at MAX_DRIFT)
        self._bursting = False  # a burst's excess was dropped, and the lead has not leaked away since
        self._behind = False  # a backlog continued the timeline across a pause, and it has not caught up
        self._burst = False  # samples were dropped as a burst's excess since the last one kept ...
        self._burst_lost = 0  # ... and their seq said this many more were missing

    # -- reported estimates -------------------------------------------------------------------------
    @property
    def rate_hz(self) -> float | None:
        """Estimated sample rate, samples per host second (None before it is known)."""
        period = self._period()
        if period is None:
            return None
        return 1e9 / (period * (1.0 + self._env.d))

    @property
    def offset_ns(self) -> int | None:
        """Host time of t_sensor_ns = 0: t_host ≈ offset_ns + (1 + drift_ppm·1e-6)·t_sensor_ns."""
        if self._env.a is None:
            return None
        return self._y_ref + round(self._env.a)

    @property
    def drift_ppm(self) -> float:
        """How much faster the host clock runs than the device timeline, ppm (0 until fitted)."""
        return self._env.d * 1e6

    def reset(self) -> None:
        """After a reconnect: the next sample continues this segment only if its time or seq matches."""
        if self._started:
            self._reconnected = True

    # -- the step -----------------------------------------------------------------------------------
    def push(self, device_time_us: int | None, seq: int | None, arrival_ns: int, queued: int = 0) -> Stamp | None:
        """Stamp one sample (device time µs and seq as sent, either may be None; arrival host ns).

        queued: how many more samples came in the same read after this one. Without device time they say
        when it was due: the link is first in, first out, so `queued` periods before the arrival.
        None means: drop it (duplicate, out of order, time backwards, a burst's excess), with the reason counted.
        """
        if queued < 0:
            raise ValueError(f"queued counts the samples after this one in its read, got {queued!r}")
        arrival_ns = int(arrival_ns)
        timed = device_time_us is not None
        new_read, self._read_ended = self._read_ended, queued == 0
        due_ns = arrival_ns
        if not timed and self._p_seg is not None:
            due_ns -= round(queued * self._p_seg * (1.0 + self._env.d))
        if not self._started:
            return self._accept(self._start(0, device_time_us, arrival_ns), device_time_us, seq, arrival_ns,
                                False, 0, due_ns)
        if self._reconnected or timed != self._timed:
            return self._after_break(device_time_us, seq, arrival_ns, due_ns)
        if timed:
            return self._push_timed(int(device_time_us), seq, arrival_ns)
        return self._push_untimed(seq, arrival_ns, due_ns, queued, new_read)

    def _push_timed(self, dev: int, seq: int | None, arrival_ns: int) -> Stamp | None:
        dt_ns = self._dev_delta_us(dev) * 1000
        if dt_ns < 0 or (dt_ns == 0 and seq is None):
            if -dt_ns > BACK_SMALL_NS or self._back_streak >= DROP_STREAK - 1:
                return self._new_segment(dev, seq, arrival_ns)
            if seq is not None and (ds := self._seq_delta(seq, None)) <= 0:
                return self._seq_backwards(ds, dev, seq, arrival_ns)  # a late sample: say so by its seq
            self._back_streak += 1
            self.errors["time_backwards"] += 1
            return None
        if dt_ns > JUMP_NS and not self._matches_host(dt_ns, arrival_ns):
            return self._new_segment(dev, seq, arrival_ns)
        if seq is not None:
            ds = self._seq_delta(seq, dt_ns / self._p_dev if self._p_dev else None)
            if ds <= 0:
                return self._seq_backwards(ds, dev, seq, arrival_ns)
            lost, reason = ds - 1, "seq_gap"
        else:
            lost, reason = self._lost_by_time(dt_ns), "time_gap"
        self._learn_period(dt_ns, lost + 1)
        if lost:
            self.errors[reason] += 1
        self._x_dev += dt_ns
        return self._accept(max(self._x_dev, self._x + 1), dev, seq, arrival_ns, lost > 0, lost)

    def _push_untimed(self, seq: int | None, arrival_ns: int, due_ns: int, queued: int,
                      new_read: bool) -> Stamp | None:
        """A sample without device time onto the even timeline (due_ns: the latest it can have been taken)."""
        host_period = self._host_period()
        slots = 1
        if seq is not None:
            slots = self._seq_delta(seq, (due_ns - self._last_due) / host_period if host_period else None)
            if slots <= 0:
                return self._seq_backwards(slots, None, seq, arrival_ns)
        if self._p_seg is None:
            return self._push_warming(slots, seq, arrival_ns)
        x = self._anchor_x + round((self._k + slots - self._anchor_k) * self._p_seg)
        lead = x + self._y_ref + self._env.a + self._env.d * x - due_ns  # > 0: its slot is after it was due
        allowance = self._allowance(due_ns)
        if lead > allowance:
            # More samples came than their period allows since the last one: a burst, whose oldest go.
            self._lead, self._lead_at = float(BURST_NS), due_ns
            return self._burst_excess(seq, slots - 1)
        if seq is None and new_read and self._silence(lead, due_ns, queued, host_period):
            self.errors["silence"] += 1
            x = self._start(self._x + round(self._p_seg), None, arrival_ns)
            return self._accept(x, None, None, arrival_ns, True, 0, due_ns)
        lost = slots - 1
        if lost:
            self.errors["seq_gap"] += 1
        self._k += slots
        if self._burst:
            # Samples were dropped before this one: its slot means nothing, its due time does. The even
            # timeline starts again there, on the line as it is.
            env = self._env
            x = max(round((due_ns - self._y_ref - env.a) / (1.0 + env.d)), self._x + 1)
            self._anchor_x, self._anchor_k = x, self._k
            lead = 0.0
        elif lead > 0 and not self._bursting:
            self._lead, self._lead_at = BURST_NS - allowance + lead, due_ns
        # The envelope learns from a sample the line puts after its due time (lowering it), except the
        # samples a burst pushed together, and from the last of a read, whose due time is its arrival.
        learn = not self._bursting if lead > 0 else due_ns == arrival_ns
        return self._accept(x, None, seq, arrival_ns, lost > 0, lost, due_ns, learn)

    def _allowance(self, due_ns: int) -> float:
        """How much further (ns) the even timeline may run ahead of when this sample was due.

        BURST_NS at once, given back at MAX_DRIFT of the time that passes (a rate not yet fitted): the
        line is lowered as much. While a burst's excess is being dropped (until that is given back),
        what is kept goes at its due time and lowers nothing, so a backlog drained read by read does not
        pass for a fast clock.
        """
        lead = max(self._lead - MAX_DRIFT * max(due_ns - self._lead_at, 0), 0.0)
        self._bursting = self._bursting and lead > 0.0
        return BURST_NS - lead

    def _silence(self, lead: float, due_ns: int, queued: int, host_period: float) -> bool:
        """Does this read (lead: of its first sample) follow a silence? Also notes a backlog to catch up.

        A read holding a silence's worth of samples or more is a held-back backlog, however long the
        pause before it: it continues the timeline, and the reads after it catch up. A short read after
        a pause, or one that finds the timeline still that far behind after a backlog, is a silence.
        """
        silence_ns = max(SILENCE_PERIODS * host_period, SILENCE_MIN_NS)
        pause = due_ns - self._last_due > silence_ns
        if (queued + 1) * host_period >= silence_ns:
            self._behind = self._behind or pause
            return False
        behind = self._behind and -lead > silence_ns
        self._behind = behind
        return pause or behind

    def _push_warming(self, slots: int, seq: int | None, arrival_ns: int) -> Stamp:
        """Before the period is known (no device time, no nominal rate): a silence is a gap in arrivals."""
        host_period = self._host_period() or DEFAULT_PERIOD_NS
        if seq is None and arrival_ns - self._last_arrival > max(SILENCE_PERIODS * host_period, SILENCE_MIN_NS):
            self.errors["silence"] += 1
            x = self._start(self._x + round(DEFAULT_PERIOD_NS), None, arrival_ns)
            return self._accept(x, None, None, arrival_ns, True, 0)
        lost = slots - 1
        if lost:
            self.errors["seq_gap"] += 1
        return self._accept(self._advance(slots, arrival_ns), None, seq, arrival_ns, lost > 0, lost)

    def _burst_excess(self, seq: int | None, lost: int) -> None:
        """Drop a sample that the time since the last one cannot hold; the next one kept is flagged a gap.

        lost: samples its seq says are missing before it; the next one kept carries them.
        """
        if not self._burst:
            self.errors["burst"] += 1  # once per run of dropped samples: once per gap flagged
        self._burst = self._bursting = True
        self.errors["burst_dropped"] += 1
        if lost:
            self.errors["seq_gap"] += 1
            self._burst_lost += lost
        if seq is not None:
            self._last_seq = seq  # it did come: the next seq is no loss
        return None

    def _after_break(self, dev: int | None, seq: int | None, arrival_ns: int, due_ns: int) -> Stamp | None:
        """The first sample after a reconnect (or a change of format): continue if it fits, else a new segment."""
        self._reconnected = False
        elapsed = due_ns - self._last_due
        if dev is not None and self._timed:
            dt_ns = self._dev_delta_us(int(dev)) * 1000
            if dt_ns > 0 and self._matches_host(dt_ns, arrival_ns):
                if seq is not None:
                    lost = max(self._seq_delta(seq, dt_ns / self._p_dev if self._p_dev else None) - 1, 0)
                    reason = "seq_gap"
                else:
                    lost, reason = self._lost_by_time(dt_ns), "time_gap"
                if lost:
                    self.errors[reason] += 1
                self._x_dev += dt_ns
                return self._accept(max(self._x_dev, self._x + 1), dev, seq, arrival_ns, True, lost)
        elif dev is None and not self._timed and seq is not None and self._last_seq is not None:
            host_period = self._host_period()
            if host_period:
                ds = self._seq_delta(seq, elapsed / host_period)
                if ds >= 1 and abs(ds * host_period - elapsed) <= CONTINUE_TOL_NS + CONTINUE_TOL_FRACTION * elapsed:
                    if ds > 1:
                        self.errors["seq_gap"] += 1
                    return self._accept(self._advance(ds, arrival_ns), None, seq, arrival_ns, True, ds - 1,
                                        due_ns)
        return self._new_segment(dev, seq, arrival_ns, due_ns)

    # -- segments -----------------------------------------------------------------------------------
    def _new_segment(self, dev: int | None, seq: int | None, arrival_ns: int, due_ns: int | None = None) -> Stamp:
        """The device restarted (or its time is not to be trusted): continue t_sensor one period on."""
        self.errors["time_jump"] += 1
        period = self._period() or DEFAULT_PERIOD_NS
        return self._accept(self._start(self._x + max(round(period), 1), dev, arrival_ns), dev, seq, arrival_ns,
                            True, 0, due_ns)

    def _start(self, x: int, dev: int | None, arrival_ns: int) -> int:
        """Begin a segment at t_sensor x: the offset is fitted afresh, the drift kept."""
        self._started = True
        self._timed = dev is not None
        self._lead, self._bursting, self._behind = 0.0, False, False
        self._x_dev = x
        self._k = self._anchor_k = 0
        self._anchor_x = x
        if self._timed:
            self._env.rebase()
        else:
            if self._p_seg is not None and self._env.sloped:
                # Fold the fitted drift into the period, so the even timeline follows the true rate.
                self._p_seg *= 1.0 + self._env.d
                self._env.rebase(drift=0.0)
                self._env.sloped = False
            else:
                self._env.rebase()
            if self._p_seg is None:
                self._warm = []
                self._warm_start = None
        return x

    def _advance(self, slots: int, arrival_ns: int) -> int:
        """t_sensor of the sample `slots` periods after the last one, on the even timeline."""
        self._k += slots
        if self._p_seg is None:
            self._warm_up(slots, arrival_ns)
        if self._p_seg is None:
            return self._x + max(round(self._provisional_period() * slots), 1)
        return self._anchor_x + round((self._k - self._anchor_k) * self._p_seg)

    def _warm_up(self, slots: int, arrival_ns: int) -> None:
        """Without device time or a nominal rate: watch the arrivals, then fix the period."""
        if self._warm_start is None or arrival_ns == self._warm_start[1]:
            self._warm_start = (self._k, arrival_ns)  # still the first burst
            return
        k0, a0 = self._warm_start
        w = self._warm
        if w and w[-1][1] == arrival_ns - a0:
            w[-1] = (self._k - k0, w[-1][1])  # the same burst: its last sample is the least delayed
        else:
            w.append((self._k - k0, arrival_ns - a0))
        if arrival_ns - a0 < WARMUP_NS or len(w) < 5:
            return
        line = _lower_hull_line([(0.0, 0.0)] + [(float(k), float(a)) for k, a in w])
        period = line[1] if line is not None and line[1] > 0 else self._provisional_period()
        self._p_seg = period
        self._warm = self._warm_start = None
        self._anchor_k, self._anchor_x = self._k - slots, self._x  # the last sample keeps its time
        # The points so far were on the provisional spacing: keep the current level, drift from here.
        self._env.rebase(keep_at=self._x, drift=0.0)

    def _provisional_period(self) -> float:
        if self._warm:
            k, a = self._warm[-1]
            if k > 0 and a > 0:
                return a / k
        return DEFAULT_PERIOD_NS

    # -- the host clock -----------------------------------------------------------------------------
    def _accept(self, x: int, dev: int | None, seq: int | None, arrival_ns: int, gap: bool, lost: int,
                due_ns: int | None = None, learn: bool = True) -> Stamp:
        """Record the sample as the last one and map its t_sensor x onto the host clock.

        due_ns: the latest host time it can have been taken at (None: its arrival); learn: the envelope
        takes its point (a segment's first point always).
        """
        due = arrival_ns if due_ns is None else due_ns
        self._x = x
        if dev is not None:
            self._last_dev = int(dev)
        self._last_seq = seq
        self._last_arrival = arrival_ns
        self._last_due = due
        self._back_streak = 0
        self.samples += 1
        if self._burst:
            gap, self._burst = True, False
            lost, self._burst_lost = lost + self._burst_lost, 0
        self.lost_total += lost
        if self._y_ref is None:
            self._y_ref = due - x
        env = self._env
        if learn or env.a is None:
            env.add(x, float(due - x - self._y_ref))
        host = x + self._y_ref + round(env.a + env.d * x)
        if host > arrival_ns:
            self.clamped += 1
        host = min(host, due)
        last = self._last_host
        if last is not None and host <= last:
            host = min(last + 1, arrival_ns)  # monotonic before due, never after the arrival
        self._last_host = host
        return Stamp(x, host, gap, lost)

    def _matches_host(self, dt_ns: int, arrival_ns: int) -> bool:
        """Does a device-time step agree with the host time that passed since the last sample?"""
        elapsed = arrival_ns - self._last_arrival
        return abs(dt_ns * (1.0 + self._env.d) - elapsed) <= CONTINUE_TOL_NS + CONTINUE_TOL_FRACTION * elapsed

    # -- device time and seq ------------------------------------------------------------------------
    def _dev_delta_us(self, dev: int) -> int:
        """Device time since the last sample, µs; a wrap is a step back by about the modulus."""
        d = dev - self._last_dev
        wrap = self.time_wrap_us
        if wrap:
            d %= wrap
            if d > wrap // 2:
                d -= wrap
        return d

    def _seq_delta(self, seq: int, expected: float | None) -> int:
        """Samples since the last one by seq (1 = the next); `expected` (from time) resolves whole wraps."""
        m = self.seq_modulo
        if self._last_seq is None:
            return 1
        d = seq - self._last_seq
        if not m:
            return d
        d %= m
        if expected is not None and expected > m / 4:
            return d + m * round((expected - d) / m)
        return d - m if d > m // 2 else d

    def _seq_backwards(self, ds: int, dev: int | None, seq: int, arrival_ns: int) -> Stamp | None:
        """A seq that did not move forward: a duplicate, a late sample, or a restart."""
        if ds < -SEQ_BACK_SMALL or self._back_streak >= DROP_STREAK - 1:
            return self._new_segment(dev, seq, arrival_ns)
        self._back_streak += 1
        self.errors["duplicate_seq" if ds == 0 else "out_of_order_seq"] += 1
        return None

    def _lost_by_time(self, dt_ns: int) -> int:
        p = self._p_dev
        if p is None or dt_ns <= 1.5 * p:
            return 0
        return max(round(dt_ns / p) - 1, 1)

    def _learn_period(self, dt_ns: int, slots: int) -> None:
        """Device period: bootstrapped from the median of the first deltas, then total time / samples."""
        if len(self._boot) < BOOT_DELTAS:
            self._boot.append(dt_ns / slots)
            if len(self._boot) == BOOT_DELTAS:
                self._p_dev = sorted(self._boot)[BOOT_DELTAS // 2] or self._p_dev
            return
        self._slots += slots
        self._span += dt_ns
        if self._span > RATE_SPAN_NS:
            self._slots *= 0.5
            self._span *= 0.5
        if self._slots >= 16 and self._span > 0:
            self._p_dev = self._span / self._slots

    def _period(self) -> float | None:
        """Samples' spacing on t_sensor, ns (device period, or the even timeline's)."""
        if self._timed:
            return self._p_dev
        if self._p_seg is not None:
            return self._p_seg
        return self._provisional_period() if self._warm else None

    def _host_period(self) -> float | None:
        p = self._period()
        return None if p is None else p * (1.0 + self._env.d)
