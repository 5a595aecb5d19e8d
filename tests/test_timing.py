"""Timeline: device time and seq unwrapped and checked, host times fitted to the arrivals' lower envelope."""

import time

import numpy as np
import pytest

from imubus_acquire.timing import Stamp, Timeline

HOST0 = 1_000_000_000  # host time of the first emission, ns
MIN_DELAY = 1_000_000  # the link's constant delay, ns
WRAP = 2**32


def bursty(emit: np.ndarray, seed: int, stall_every_s: float = 7.0) -> np.ndarray:
    """Arrival times of samples emitted at `emit` (host ns) over a USB-serial-like link.

    Every 8-16 ms the link releases all samples emitted so far in one chunk, which arrives
    MIN_DELAY plus 0-5 ms later, every sample of it at the same time; every stall_every_s the
    link stalls for 50 ms.
    """
    rng = np.random.default_rng(seed)
    arrival = np.empty(len(emit), dtype=np.int64)
    t, i, last = float(emit[0]), 0, 0
    next_stall = emit[0] + stall_every_s * 1e9
    while i < len(emit):
        t += rng.uniform(8e6, 16e6)
        if t > next_stall:
            t += 50e6
            next_stall += stall_every_s * 1e9
        j = int(np.searchsorted(emit, t, side="right"))
        if j > i:
            last = max(last, int(t + MIN_DELAY + rng.uniform(0, 5e6)))
            arrival[i:j] = last
            i = j
    return arrival


def device_stream(rate_hz: float, seconds: float, drift_ppm: float, seed: int, dev0_us: int = WRAP - 3_000_000):
    """A device sampling at rate_hz by its own clock: (device ns since start, true host emission, arrival)."""
    x = np.arange(int(rate_hz * seconds)) * (1e9 / rate_hz)
    x = np.floor(x / 1000) * 1000  # the device stamps whole µs
    emit = HOST0 + x * (1 + drift_ppm * 1e-6)
    return x.astype(np.int64), emit, bursty(emit, seed), dev0_us


def run(tl: Timeline, devs, seqs, arrivals):
    """Push every sample; the stamps (None for dropped ones)."""
    return [tl.push(None if d is None else int(d), None if s is None else int(s), int(a))
            for d, s, a in zip(devs, seqs, arrivals)]


def queued(arrivals, read_max: int | None = None) -> np.ndarray:
    """How many samples follow each one in its read, as the serial source says: a read is the samples
    sharing an arrival, cut into reads of at most read_max (a tty hands a backlog over in pieces)."""
    arrivals = np.asarray(arrivals)
    starts = np.r_[0, np.flatnonzero(np.diff(arrivals)) + 1]
    ends = np.r_[starts[1:], len(arrivals)]
    out = np.empty(len(arrivals), dtype=np.int64)
    for a, b in zip(starts, ends):
        size = read_max or b - a
        for c in range(a, b, size):
            d = min(c + size, b)
            out[c:d] = np.arange(d - c)[::-1]
    return out


def run_reads(tl: Timeline, arrivals, read_max: int | None = None):
    """Push samples without device time or seq, read by read as the serial source does; the stamps."""
    return [tl.push(None, None, int(a), int(q)) for a, q in zip(arrivals, queued(arrivals, read_max))]


def arrays(stamps):
    ok = [s for s in stamps if s is not None]
    return (np.array([s.t_sensor_ns for s in ok]), np.array([s.t_host_ns for s in ok]),
            np.array([s.gap for s in ok]), np.array([s.lost for s in ok]))


def check_host_times(host, arrival):
    assert np.all(host <= arrival), "a sample stamped after its own arrival"
    assert np.all(np.diff(host) >= 0), "host times not monotonic"


# -- device time: accuracy of the clock mapping -------------------------------------------------------

@pytest.mark.parametrize("rate_hz, drift_ppm, seed, p99_us", [
    (200, 100, 1, 600), (200, -100, 2, 600), (1000, 100, 3, 400), (1000, -100, 4, 400)])
def test_bursty_device_time_mapped_onto_the_host_clock(rate_hz, drift_ppm, seed, p99_us):
    x, emit, arrival, dev0 = device_stream(rate_hz, 60, drift_ppm, seed)
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    n = len(x)
    devs = (dev0 + x // 1000) % WRAP  # wraps 3 s in
    seqs = (np.arange(n) + 65000) % 65536  # wraps after 536 samples
    stamps = run(tl, devs[: n // 2], seqs[: n // 2], arrival[: n // 2])
    drift_at_30s = tl.drift_ppm
    stamps += run(tl, devs[n // 2:], seqs[n // 2:], arrival[n // 2:])
    t_sensor, host, gap, lost = arrays(stamps)
    assert len(t_sensor) == n and not gap.any() and not lost.any() and not tl.errors
    assert np.array_equal(t_sensor, x)  # unwrapped across the wrap, exactly the device's time
    check_host_times(host, arrival)
    settled = slice(int(10 * rate_hz), None)
    err = host[settled] - (emit[settled] + MIN_DELAY)
    assert np.percentile(np.abs(err), 99) < p99_us * 1000
    jitter = np.diff(host[settled]) - np.diff(emit[settled])  # vs the true spacing
    assert np.percentile(np.abs(jitter), 99) < 10_000  # 10 µs
    assert np.abs(jitter).max() < 300_000  # no step in the mapping once settled
    assert abs(drift_at_30s - drift_ppm) < 25
    assert abs(tl.drift_ppm - drift_ppm) < 10
    assert tl.rate_hz == pytest.approx(rate_hz / (1 + drift_ppm * 1e-6), rel=1e-5)
    assert tl.offset_ns == pytest.approx(HOST0 + MIN_DELAY, abs=p99_us * 1000)


def test_mapping_without_drift_and_steady_link_is_tight():
    """A link with a fixed delay: the mapping is the delay itself, to the µs."""
    x = np.arange(5000) * 2_000_000
    tl = Timeline(time_wrap_us=WRAP)
    stamps = run(tl, x // 1000, [None] * len(x), HOST0 + x + MIN_DELAY)
    _, host, _, _ = arrays(stamps)
    assert np.abs(host - (HOST0 + x + MIN_DELAY)).max() <= 1_000
    assert abs(tl.drift_ppm) < 0.1


# -- device time: wraps, drops, gaps, restarts ----------------------------------------------------------

def steady(n, period_us=5000, dev0=WRAP - 100_000, seq0=65530):
    """n samples at period_us, arriving 1 ms after emission: (device µs wrapped, seq wrapped, arrival ns)."""
    k = np.arange(n)
    return (dev0 + k * period_us) % WRAP, (seq0 + k) % 65536, HOST0 + k * period_us * 1000 + MIN_DELAY


def test_duplicates_and_out_of_order_are_dropped_and_counted():
    devs, seqs, arrivals = steady(200)
    order = list(range(50)) + [49, 49] + list(range(50, 120)) + [121, 120] + list(range(122, 200))
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    stamps = [tl.push(int(devs[i]), int(seqs[i]), int(arrivals[max(i, 121)] if i in (120, 121) else arrivals[i]))
              for i in order]
    dropped = [order[j] for j, s in enumerate(stamps) if s is None]
    assert dropped == [49, 49, 120]
    assert tl.errors == {"duplicate_seq": 2, "out_of_order_seq": 1, "seq_gap": 1}
    s121 = stamps[order.index(121)]
    assert s121.gap and s121.lost == 1  # 120 never made it into the stream
    t_sensor, host, _, _ = arrays(stamps)
    assert np.all(np.diff(t_sensor) > 0)


def test_seq_gaps_are_flagged_with_the_number_lost():
    devs, seqs, arrivals = steady(30_000, period_us=1000)
    lost_at = {100: 1, 300: 5, 5_000: 1_500}  # index of the first survivor -> samples missing before it
    keep = np.ones(len(devs), bool)
    for i, n in lost_at.items():
        keep[i - n:i] = False
    idx = np.nonzero(keep)[0]
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    stamps = run(tl, devs[idx], seqs[idx], arrivals[idx])
    t_sensor, _, gap, lost = arrays(stamps)
    assert {int(idx[j]): int(lost[j]) for j in np.nonzero(gap)[0]} == lost_at
    assert tl.errors == {"seq_gap": 3} and tl.lost_total == sum(lost_at.values())
    assert np.array_equal(t_sensor, (idx - idx[0]) * 1_000_000)  # device time, losses and all


def test_a_loss_longer_than_the_seq_wrap_is_counted_through_device_time():
    """70 000 samples missing at 1 kHz: seq (u16) wrapped once in between, device time says by how much."""
    k = np.r_[np.arange(100), np.arange(70_100, 70_200)]
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    stamps = run(tl, k * 1000, k % 65536, HOST0 + k * 1_000_000 + MIN_DELAY)
    after = stamps[100]
    assert after.gap and after.lost == 70_000 and tl.errors == {"seq_gap": 1}
    assert after.t_sensor_ns == 70_100 * 1_000_000


def test_time_gaps_without_seq_are_counted_from_the_period():
    devs, _, arrivals = steady(2000, period_us=5000)
    keep = np.ones(2000, bool)
    keep[500:503] = False  # 3 lost
    keep[1000:1001] = False  # 1 lost
    idx = np.nonzero(keep)[0]
    tl = Timeline(time_wrap_us=WRAP)
    stamps = run(tl, devs[idx], [None] * len(idx), arrivals[idx])
    _, _, gap, lost = arrays(stamps)
    assert {int(idx[j]): int(lost[j]) for j in np.nonzero(gap)[0]} == {503: 3, 1001: 1}
    assert tl.errors == {"time_gap": 2}
    assert tl.rate_hz == pytest.approx(200, rel=1e-4)


def test_device_time_jitter_is_no_gap():
    """A device whose loop is not timer driven: ±30 % jitter in its timestamps, nothing lost."""
    rng = np.random.default_rng(5)
    t_us = np.cumsum(rng.uniform(3500, 6500, 3000)).astype(np.int64)
    tl = Timeline(time_wrap_us=WRAP)
    stamps = run(tl, t_us, [None] * len(t_us), HOST0 + t_us * 1000 + MIN_DELAY)
    assert not any(s.gap for s in stamps) and not tl.errors
    assert tl.rate_hz == pytest.approx(1e6 / 5000, rel=0.02)


def test_small_step_back_in_time_is_dropped():
    devs, _, arrivals = steady(100)
    tl = Timeline(time_wrap_us=WRAP)
    run(tl, devs[:50], [None] * 50, arrivals[:50])
    assert tl.push(int(devs[49]) - 2000, None, int(arrivals[50])) is None  # 2 ms back
    assert tl.push(int(devs[49]), None, int(arrivals[50])) is None  # time not moving, no seq
    s = tl.push(int(devs[50]), None, int(arrivals[50]))
    assert s is not None and not s.gap and s.t_sensor_ns == 50 * 5_000_000
    assert tl.errors == {"time_backwards": 2}


def test_device_restart_starts_a_new_segment():
    x, emit, arrival, dev0 = device_stream(200, 40, 50, seed=7, dev0_us=0)
    n = len(x)
    cut = n // 2
    devs = x // 1000
    devs[cut:] -= devs[cut] - 3000  # restarted: its clock starts again at 3 ms
    seqs = np.arange(n)
    seqs[cut:] -= cut  # and so does seq
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    stamps = run(tl, devs, seqs, arrival)
    t_sensor, host, gap, lost = arrays(stamps)
    assert len(t_sensor) == n
    assert np.all(np.diff(t_sensor) > 0)
    assert list(np.nonzero(gap)[0]) == [cut] and lost[cut] == 0
    assert t_sensor[cut] == t_sensor[cut - 1] + 5_000_000  # one period on
    assert np.array_equal(np.diff(t_sensor[cut:]), np.diff(devs[cut:]) * 1000)
    assert tl.errors == {"time_jump": 1}
    check_host_times(host, arrival)
    # The drift survives the restart; the offset is found again within seconds.
    settled = slice(cut + 5 * 200, None)
    assert np.percentile(np.abs(host[settled] - emit[settled] - MIN_DELAY), 99) < 1_000_000
    assert abs(tl.drift_ppm - 50) < 15


def test_backwards_streak_means_a_restart_after_all():
    """A device whose clock restarted 60 ms behind where it was: three 'small' steps back in a row."""
    devs, _, arrivals = steady(100)
    tl = Timeline(time_wrap_us=WRAP)
    run(tl, devs[:50], [None] * 50, arrivals[:50])
    back = int(devs[49]) - 60_000
    later = run(tl, [back, back + 5000, back + 10_000, back + 15_000], [None] * 4, arrivals[50:54])
    assert later[:2] == [None, None] and later[2].gap and later[3] is not None
    assert tl.errors == {"time_backwards": 2, "time_jump": 1}


def test_reset_continues_a_device_that_kept_running():
    """Unplugged for 2 s, the device kept its clock: the same segment, with 400 samples lost."""
    devs, seqs, arrivals = steady(1000)
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    run(tl, devs[:300], seqs[:300], arrivals[:300])
    offset = tl.offset_ns
    tl.reset()
    stamps = run(tl, devs[700:], seqs[700:], arrivals[700:])
    assert stamps[0].gap and stamps[0].lost == 400 and stamps[0].t_sensor_ns == 700 * 5_000_000
    assert not any(s.gap for s in stamps[1:])
    assert tl.errors == {"seq_gap": 1}
    assert abs(tl.offset_ns - offset) < 10_000
    assert stamps[0].t_host_ns == pytest.approx(int(arrivals[700]), abs=10_000)


def test_reset_after_a_device_restart_starts_a_new_segment():
    devs, seqs, arrivals = steady(1000, dev0=0, seq0=0)
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    first = run(tl, devs[:300], seqs[:300], arrivals[:300])
    tl.reset()
    stamps = run(tl, devs[:300], seqs[:300], arrivals[700:])  # it starts again from zero, 2 s later
    assert stamps[0].gap and stamps[0].t_sensor_ns == first[-1].t_sensor_ns + 5_000_000
    assert tl.errors == {"time_jump": 1}
    assert all(s.t_host_ns <= a for s, a in zip(stamps, arrivals[700:]))
    assert stamps[-1].t_host_ns == pytest.approx(int(arrivals[999]), abs=10_000)  # a steady link: arrival


def test_forward_jump_not_matching_the_host_clock_is_a_new_segment():
    devs, _, arrivals = steady(100)
    tl = Timeline(time_wrap_us=WRAP)
    run(tl, devs[:50], [None] * 50, arrivals[:50])
    s = tl.push(int(devs[50]) + 30_000_000, None, int(arrivals[50]))  # 30 s ahead, 5 ms later
    assert s.gap and s.t_sensor_ns == 50 * 5_000_000 and tl.errors == {"time_jump": 1}


@pytest.mark.parametrize("step_ns", [1_000_000_000, -1_000_000_000])
def test_host_clock_step_is_followed(step_ns):
    """The host clock is set 1 s forward (or back) mid-stream: the mapping follows within seconds."""
    devs, seqs, arrivals = steady(4000)
    arrivals = arrivals.copy()
    arrivals[2000:] += step_ns
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    stamps = run(tl, devs, seqs, arrivals)
    host = np.array([s.t_host_ns for s in stamps])
    assert np.all(host <= arrivals)
    assert np.abs(host[2000 + 3 * 200:] - arrivals[2000 + 3 * 200:]).max() < 10_000  # a steady link: arrival
    assert np.all(np.diff(host[2001:]) > 0)
    assert not any(s.gap for s in stamps) and not tl.errors


def stalled(rate_hz: float, before_s: float, stall_s: float, after_s: float, drain_rate_hz: float | None,
            seed: int = 17):
    """Emission and arrival (host ns) of a stream whose output is held for stall_s, then flushed.

    The samples held back arrive in one read (drain_rate_hz None) or drain at drain_rate_hz; the link
    is first in, first out, so the samples emitted while the backlog drains arrive after it.
    """
    emit = HOST0 + np.arange(int(rate_hz * (before_s + stall_s + after_s))) * (1e9 / rate_hz)
    arrival = bursty(emit, seed)
    held = slice(int(rate_hz * before_s), int(rate_hz * (before_s + stall_s)))
    release = emit[held.start] + stall_s * 1e9 + MIN_DELAY
    n = held.stop - held.start
    arrival[held] = release if drain_rate_hz is None else release + np.arange(n) * (1e9 / drain_rate_hz)
    return emit, np.maximum.accumulate(arrival), held


@pytest.mark.parametrize("drain_rate_hz", [None, 2000.0])  # flushed in one read, or drained at 10x the rate
def test_device_time_backlog_after_a_stall_keeps_its_device_times(drain_rate_hz):
    """250 s of samples held back, then delivered late: device time says when they were taken."""
    emit, arrival, held = stalled(200, 20, 250, 60, drain_rate_hz)
    tl = Timeline(time_wrap_us=WRAP)
    stamps = run(tl, (emit - HOST0) // 1000, [None] * len(emit), arrival)
    _, host, gap, _ = arrays(stamps)
    check_host_times(host, arrival)
    assert not gap.any() and not tl.errors
    err = np.abs(host - (emit + MIN_DELAY))
    # The backlog too: its late arrival is no new offset (what is left is 20 s of drift fit carried over 250 s).
    assert err[10 * 200:].max() < 10_000_000
    assert np.percentile(err[-20 * 200:], 99) < 1_000_000  # and the fit is as tight as before it
    assert abs(tl.drift_ppm) < 10


# -- no device time ----------------------------------------------------------------------------------

@pytest.mark.parametrize("by_read", [False, True])  # told how many follow in the read, or not
@pytest.mark.parametrize("nominal", [None, 98.0])  # no rate given, or one 2 % off
def test_without_device_time_an_even_timeline(nominal, by_read):
    true_rate = 100.0
    x, emit, arrival, _ = device_stream(true_rate, 40, 0, seed=11)
    tl = Timeline(nominal_rate_hz=nominal)
    stamps = run_reads(tl, arrival) if by_read else run(tl, [None] * len(x), [None] * len(x), arrival)
    t_sensor, host, gap, _ = arrays(stamps)
    assert len(t_sensor) == len(x) and not gap.any() and not tl.errors
    steps = np.diff(t_sensor[0 if nominal else 300:])  # without a rate: fixed after a 2 s warm-up
    assert steps.max() - steps.min() <= 1
    period = 1e9 / nominal if nominal else steps.mean()
    assert np.abs(steps - period).max() <= 1
    if nominal is None:
        assert period == pytest.approx(1e7, rel=5e-3)
    assert tl.rate_hz == pytest.approx(true_rate, rel=5e-3)
    check_host_times(host, arrival)
    settled = slice(10 * 100, None)
    assert np.percentile(np.abs(host[settled] - emit[settled] - MIN_DELAY), 99) < 2_000_000


def test_without_device_time_seq_gaps_skip_slots():
    k = np.r_[np.arange(200), np.arange(205, 400)]
    tl = Timeline(nominal_rate_hz=200, seq_modulo=256)
    stamps = run(tl, [None] * len(k), k % 256, HOST0 + k * 5_000_000 + MIN_DELAY)
    t_sensor, _, gap, lost = arrays(stamps)
    assert np.array_equal(t_sensor, k * 5_000_000)
    assert list(np.nonzero(gap)[0]) == [200] and lost[200] == 5 and tl.errors == {"seq_gap": 1}


def test_without_device_time_a_long_silence_resynchronises():
    k = np.r_[np.arange(500), np.arange(700, 1200)]  # 2 s with nothing at 100 Hz
    arrivals = HOST0 + k * 10_000_000 + MIN_DELAY
    tl = Timeline(nominal_rate_hz=100)
    stamps = run(tl, [None] * len(k), [None] * len(k), arrivals)
    t_sensor, host, gap, _ = arrays(stamps)
    assert list(np.nonzero(gap)[0]) == [500] and tl.errors == {"silence": 1}
    assert np.all(np.diff(t_sensor) > 0)
    check_host_times(host, arrivals)
    assert np.abs(host[520:] - arrivals[520:]).max() < 10_000  # back on the arrivals (a steady link)


@pytest.mark.parametrize("rate_hz", [205.0, 195.0])
def test_without_device_time_a_rate_off_the_nominal_is_absorbed(rate_hz):
    """The device really sends 205 (or 195) Hz where 200 was said: the drift fit takes it up, for good."""
    emit = HOST0 + np.arange(int(rate_hz * 120)) * (1e9 / rate_hz)
    arrival = bursty(emit, 31)
    tl = Timeline(nominal_rate_hz=200)
    _, host, gap, _ = arrays(run(tl, [None] * len(emit), [None] * len(emit), arrival))
    assert len(host) == len(emit) and not gap.any() and not tl.errors
    check_host_times(host, arrival)
    err = np.abs(host - emit - MIN_DELAY)[int(10 * rate_hz):]
    assert np.percentile(err, 99) < 2_000_000 and err[-int(60 * rate_hz):].max() < 5_000_000
    assert tl.rate_hz == pytest.approx(rate_hz, rel=1e-4)


def flushed(stall_s: float, held: int, after_s: float = 20.0, seed: int = 21):
    """Arrivals of 20 s of a 200 Hz stream, then a stall after which `held` samples arrive in one read.

    With held = 200·stall_s the backlog is what the stall held back; with more, it holds samples that
    no elapsed time accounts for (a buffer flushed). Returns the arrivals and where the backlog starts.
    """
    before = bursty(HOST0 + np.arange(20 * 200) * 5e6, seed)
    release = int(before[-1] + stall_s * 1e9)
    after = bursty(release + np.arange(1, int(after_s * 200)) * 5e6, seed + 1)
    return np.maximum.accumulate(np.r_[before, np.full(held, release), after]), len(before)


@pytest.mark.parametrize("nominal", [200.0, None])
def test_without_device_time_a_burst_beyond_the_elapsed_time_drops_its_oldest(nominal):
    """50 000 samples more than a 1 s stall can hold, in one read: the even timeline would run 250 s ahead."""
    arrival, start = flushed(1.0, 50_200)
    tl = Timeline(nominal_rate_hz=nominal)
    stamps = run_reads(tl, arrival[:start])
    offset = tl.offset_ns
    stamps += run_reads(tl, arrival[start:])
    kept = np.array([s is not None for s in stamps])
    t_sensor, host, gap, _ = arrays(stamps)
    check_host_times(host, arrival[kept])
    assert np.all(np.diff(t_sensor) > 0)
    # The oldest go, counted; what the stall's second holds (the last 200 or so) stays, the first of it
    # flagged GAP.
    dropped = int((~kept).sum())
    assert tl.errors == {"burst": 1, "burst_dropped": dropped} and abs(dropped - 50_000) <= 5
    assert not kept[start:start + dropped].any() and kept[start + dropped:].all()
    assert list(np.flatnonzero(gap)) == [start]
    # The timeline stays on the wall clock: the host time of t_sensor 0 moves by the link's jitter only.
    assert abs(tl.offset_ns - offset) < 20_000_000
    # Back at the live edge from the burst's last sample on: as close to the arrivals as before it.
    lag = arrival[kept] - host
    live = start + 50_200 - dropped - 1
    assert lag[live:].max() < 100_000_000 and np.median(lag[live:]) < np.median(lag[2000:start]) + 1_000_000
    assert tl.rate_hz == pytest.approx(200, rel=5e-3) and abs(tl.drift_ppm) < 5000


def test_without_device_time_a_burst_with_seq_counts_only_what_seq_says_is_lost():
    """A csv device numbering its lines: the burst's dropped samples are no loss, its skipped seqs are."""
    arrival, start = flushed(1.0, 50_200)
    seqs = np.arange(len(arrival))
    keep = np.ones(len(arrival), bool)
    keep[start + 100:start + 103] = False  # 3 lost among the oldest of the burst, dropped anyway
    keep[start + 50_300:start + 50_302] = False  # 2 lost among the live samples after it
    tl = Timeline(nominal_rate_hz=200, seq_modulo=65536)
    stamps = [tl.push(None, int(q) % 65536, int(a), int(n))
              for q, a, n in zip(seqs[keep], arrival[keep], queued(arrival[keep]))]
    kept = np.array([st is not None for st in stamps])
    _, host, gap, lost = arrays(stamps)
    check_host_times(host, arrival[keep][kept])
    assert tl.errors == {"burst": 1, "burst_dropped": (~kept).sum(), "seq_gap": 2} and tl.lost_total == 5
    assert gap.sum() == 2 and lost.sum() == 5  # the first kept after the burst, the sample after the loss


@pytest.mark.parametrize("read_max", [None, 195])  # one read, or the pieces a tty hands it over in
def test_without_device_time_a_backlog_the_stall_holds_keeps_its_times(read_max):
    """250 s stalled, the 50 000 samples held back flushed at once: each gets its period back in time."""
    arrival, start = flushed(250.0, 50_000)
    tl = Timeline(nominal_rate_hz=200)
    t_sensor, host, gap, _ = arrays(run_reads(tl, arrival, read_max))
    assert len(host) == len(arrival) and not gap.any() and not tl.errors
    check_host_times(host, arrival)
    backlog = slice(start, start + 50_000)
    assert np.abs(np.diff(host[backlog]) - 5_000_000).max() < 1_000  # the period, with the drift fitted
    lag = arrival - host
    assert lag[backlog.stop - 1] <= lag[2000:start].max()  # the last of it, as late as any live sample
    assert np.diff(t_sensor).max() == 5_000_000


def test_without_device_time_a_backlog_short_of_its_stall_is_a_silence_after_it():
    """A 2 s stall of which only the first 100 samples were kept (a buffer full): gap on the next read."""
    arrival, start = flushed(2.0, 100)
    tl = Timeline(nominal_rate_hz=200)
    stamps = run_reads(tl, arrival)
    _, host, gap, _ = arrays(stamps)
    check_host_times(host, arrival)
    assert tl.errors == {"silence": 1} and list(np.flatnonzero(gap)) == [start + 100]
    assert np.diff(host[start - 1:start + 100]).max() < 6_000_000  # the backlog follows on from before
    assert (arrival - host)[start + 100:].max() < 100_000_000  # and then the timeline is live again


def test_without_device_time_a_burst_drained_over_many_reads():
    """A 1 s stall, then 20 000 samples too many drained over 10 s, read every 10 ms."""
    before = bursty(HOST0 + np.arange(20 * 200) * 5e6, 41)
    release = before[-1] + 1e9
    sent = release + np.arange(20_000 + 200 + 10 * 200) / 2400 * 1e9  # 2400 lines/s: 12 x the rate
    drained = (np.floor((sent - release) / 1e7) + 1) * 1e7 + release  # each read takes what came in 10 ms
    after = bursty(sent[-1] + np.arange(1, 20 * 200) * 5e6, 42)
    arrival = np.maximum.accumulate(np.r_[before, drained, after]).astype(np.int64)
    tl = Timeline(nominal_rate_hz=200)
    stamps = run_reads(tl, arrival)
    kept = np.array([s is not None for s in stamps])
    t_sensor, host, gap, _ = arrays(stamps)
    check_host_times(host, arrival[kept])
    assert set(tl.errors) == {"burst", "burst_dropped"} and tl.errors["burst_dropped"] == (~kept).sum() > 20_000
    assert tl.errors["burst"] == gap.sum() > 1  # a burst in each read of the drain, each one gap ...
    after_drop = ~kept[np.flatnonzero(kept) - 1]
    assert np.array_equal(gap, after_drop)  # ... on the first sample kept after the dropped ones
    # Each read keeps what the 10 ms since the last can hold; the clock mapping learns nothing from it.
    end = np.searchsorted(np.flatnonzero(kept), len(before) + len(drained))
    assert (arrival[kept] - host)[end:].max() < 100_000_000
    assert abs(tl.drift_ppm) < 500 and tl.rate_hz == pytest.approx(200, rel=1e-3)


# -- interface -------------------------------------------------------------------------------------------

def test_stamp_and_estimates_before_any_sample():
    tl = Timeline()
    assert tl.rate_hz is None and tl.offset_ns is None and tl.drift_ppm == 0.0
    s = tl.push(123, 7, 5_000)
    assert s == Stamp(0, 5_000, False, 0)
    tl.reset()  # before a second sample: harmless


@pytest.mark.parametrize("kwargs", [dict(nominal_rate_hz=0), dict(nominal_rate_hz=float("nan")),
                                    dict(time_wrap_us=1), dict(seq_modulo=0)])
def test_bad_configuration_is_refused(kwargs):
    with pytest.raises(ValueError):
        Timeline(**kwargs)


def test_a_negative_queued_count_is_refused():
    with pytest.raises(ValueError, match="queued"):
        Timeline().push(None, None, 5_000, queued=-1)


def test_push_is_cheap():
    x, _, arrival, dev0 = device_stream(1000, 20, 30, seed=13)
    devs = ((dev0 + x // 1000) % WRAP).tolist()
    seqs = (np.arange(len(x)) % 65536).tolist()
    arrival = arrival.tolist()
    tl = Timeline(time_wrap_us=WRAP, seq_modulo=65536)
    push = tl.push
    start = time.perf_counter()
    for d, s, a in zip(devs, seqs, arrival):
        push(d, s, a)
    per_push_us = (time.perf_counter() - start) / len(devs) * 1e6
    print(f"Timeline.push: {per_push_us:.2f} µs per sample")
    assert per_push_us < 50
