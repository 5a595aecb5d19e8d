"""What every registered algorithm must do: the BROAD conformance table, update() equal to run_batch at
every parameter's bounds, parameters named by their units, state saved and restored."""

import dataclasses
import functools
import math

import numpy as np
import pytest

from conftest import SHARED_DATA
from imubus.evaluate import loaders, metrics
from imubus_contract import units
from imubus_contract.messages import ACC_SATURATED, GYRO_SATURATED, HAS_BIAS, INPUT_REJECTED
from imubus_fuse import attitude, filters
from imubus_fuse.filters import driver

ALGORITHMS = filters.names()
LIVE = [n for n in ALGORITHMS if not filters.get(n).offline_only]
NAN, INF = math.nan, math.inf

# -- BROAD: one table of bounds, RMSE of the inclination error during motion (deg) ---------------------------
BROAD = SHARED_DATA / "broad"
TRIALS = ["02_undisturbed_slow_rotation_B", "07_undisturbed_fast_rotation_B", "15_undisturbed_fast_translation_A",
          "25_disturbed_tapping_B"]
# Measured with the defaults, then a margin of numeric noise only (a few hundredths of a degree):
MEASURED = {
    "fusion": (0.41, 1.97, 14.47, 2.16),
    "inertial": (0.42, 1.03, 0.47, 0.39),
    "kalman": (0.56, 1.23, 0.83, 0.55),
    "madgwick": (0.65, 2.00, 3.61, 1.80),
    "mahony": (0.52, 1.71, 5.35, 1.51),
    "smoother": (0.31, 0.96, 0.56, 0.27),
    "starlino": (3.04, 16.07, 60.98, 10.37),
    "starlino_adaptive": (0.67, 2.04, 5.83, 2.48),
    "starlino_bias": (0.52, 1.98, 8.07, 2.57),
    "starlino_dcm": (2.67, 14.01, 60.77, 10.36),
    "starlino_plus": (0.41, 1.04, 0.56, 0.43),
    "starlino_tau": (0.59, 1.99, 8.02, 2.62),
    "vqf": (0.43, 1.02, 0.47, 0.38),
    "vqf_offline": (0.31, 0.96, 0.56, 0.27),
}
BOUNDS = {(name, trial): x + 0.02 for name, row in MEASURED.items() for trial, x in zip(TRIALS, row)}
# The yardstick an algorithm not in the table (a new file in filters/) must beat: the seed's filter.
YARDSTICK = "starlino"
# The seed's published figures at wGyro = 10 and VQF 6D's (shared/data/broad/README.md), reproduced.
PUBLISHED = {"starlino": (3.0, 16.1, 61.0, 10.4), "vqf": (0.43, 1.02, 0.47, 0.38)}


@functools.cache
def _trial(trial: str) -> loaders.Recording:
    path = BROAD / f"{trial}.csv"
    if not path.exists():
        pytest.skip(f"{path} is not available")
    return loaders.load(path)


@functools.cache
def broad_rmse(name: str, trial: str) -> float:
    rec = _trial(trial)
    res, _ = metrics.run(metrics.Spec(name, name), rec)
    return metrics.summary(metrics.inclination_error_deg(res.up, rec.q_true), rec.moving & rec.has_truth)["rmse_deg"]


@pytest.mark.parametrize("trial", TRIALS)
@pytest.mark.parametrize("name", ALGORITHMS)
def test_broad_conformance(name, trial):
    bound = BOUNDS.get((name, trial)) or broad_rmse(YARDSTICK, trial)
    assert broad_rmse(name, trial) <= bound, f"{name} on {trial}: {broad_rmse(name, trial):.3f} deg > {bound:.3f}"


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_broad_published_figures_are_reproduced(name):
    for trial, figure in zip(TRIALS, PUBLISHED[name]):
        assert broad_rmse(name, trial) == pytest.approx(figure, rel=0.05, abs=0.02), trial


@pytest.mark.parametrize("trial", TRIALS)
def test_broad_the_best_filters_against_vqf(trial):
    vqf = broad_rmse("vqf", trial)
    live = min(broad_rmse(n, trial) for n in LIVE if n != "vqf")
    assert live <= vqf + 0.01  # the best imubus filter is as good as VQF (inertial, within a hundredth)
    assert broad_rmse("starlino_plus", trial) <= 1.5 * vqf  # the improved seed filter: within 2x, by a margin
    assert broad_rmse("smoother", trial) <= broad_rmse("vqf_offline", trial) + 0.01  # VQF's own offline mode


# -- run_batch equals update() sample by sample, at every parameter's bounds ---------------------------------
def _hostile(seed, n=600):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(1_000_000, 20_000_000, n))  # ns, 1-20 ms apart
    t[rng.random(n) < 0.02] -= 30_000_000  # back in time, within max_dt: rejected
    t[rng.integers(n)] += 3_000_000_000  # a jump: re-initialises
    up_true = np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93])
    acc = 9.81 * up_true + rng.normal(0, 2.0, (n, 3))
    gyro = rng.normal(0, 1.0, (n, 3))
    pool = [NAN, INF, -INF, 0.0, 1e308, 1e-310]
    for k in np.flatnonzero(rng.random(n) < 0.05):
        (gyro, acc)[rng.integers(2)][k, rng.integers(3)] = pool[rng.integers(len(pool))]
    acc[rng.random(n) < 0.01] = 0.0
    in_flags = np.zeros(n, dtype=np.uint32)
    in_flags[rng.random(n) < 0.05] |= ACC_SATURATED
    in_flags[rng.random(n) < 0.05] |= GYRO_SATURATED
    return t, gyro, acc, in_flags


def _at_bounds(f) -> list:
    """A parameter's values at both ends of its range (an open or missing end: just inside, or far out)."""
    if type(f.default) is bool:
        return [False, True]
    m = f.metadata
    low = m["ge"] if m.get("ge") is not None else (m["gt"] + max(abs(m["gt"]) * 1e-6, 1e-6)
                                                   if m.get("gt") is not None else -1e6)
    high = m["le"] if m.get("le") is not None else (m["lt"] * (1 - 1e-6) if m.get("lt") is not None else 1e6)
    return [type(f.default)(low), type(f.default)(high)]


def _grid_for(name: str) -> list[dict]:
    """The defaults; each parameter at its lower and at its upper bound; all at their lower, all at their upper."""
    fields = dataclasses.fields(filters.get(name).Params)
    one = [{f.name: v} for f in fields for v in _at_bounds(f)]
    return [{}] + one + [{f.name: _at_bounds(f)[k] for f in fields} for k in range(2)]


def _grid():
    cases = []
    for name in LIVE:
        values = _grid_for(name)
        ids = [_label(v, k, len(values)) for k, v in enumerate(values)]
        cases += [pytest.param(name, v, id=f"{name}-{i}") for v, i in zip(values, ids)]
    return cases


def _label(values: dict, k: int, n: int) -> str:
    if k == 0:
        return "defaults"
    if k >= n - 2:
        return "all-low" if k == n - 2 else "all-high"
    ((param_name, value),) = values.items()
    return f"{param_name}={value}"


@pytest.mark.parametrize("name, values", _grid())
def test_run_batch_equals_update_at_the_parameters_bounds(name, values):
    cls = filters.get(name)
    params = cls.Params(**values)
    t, gyro, acc, in_flags = _hostile(len(values))
    live = cls(params)
    n = len(t)
    up, q, bias, flags = np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, 3)), np.zeros(n, dtype=np.uint32)
    carry = 0.0  # the time since the last accepted sample, summed as the runner's intervals are
    for i in range(n):
        dt = carry + (0.0 if i == 0 else (t[i] - t[i - 1]) * 1e-9)
        fl = live.update(gyro[i].tolist(), acc[i].tolist(), dt, not in_flags[i] & ACC_SATURATED,
                         not in_flags[i] & GYRO_SATURATED)
        carry = dt if fl & INPUT_REJECTED else 0.0
        flags[i], up[i], q[i] = fl, live.up, live.quaternion
        if fl & HAS_BIAS:
            bias[i] = live.bias
    batched = cls(params)
    runner = attitude.Runner(batched)
    # Uneven batches: the state and the time of the last accepted sample carry over between them.
    cuts = [0, 1, 7, 300, 301, n]
    parts = [runner.run(t[a:b], gyro[a:b], acc[a:b], in_flags[a:b]) for a, b in zip(cuts, cuts[1:])]
    assert np.array_equal(np.concatenate([p.flags for p in parts]), flags)
    for field, want in (("up", up), ("q", q), ("bias", bias)):
        got = np.concatenate([getattr(p, field) for p in parts])
        assert np.all(np.isfinite(got)), field
        np.testing.assert_allclose(got, want, atol=1e-9, rtol=0, err_msg=field)
    assert batched.rejected == live.rejected
    assert live.rejected["time_jump"] >= 1 or params.max_dt > 3.0  # the stream's 3 s jump, unless max_dt allows it


# -- parameters carry their units; compiled filters get them in SI ------------------------------------------
@pytest.mark.parametrize("name", ALGORITHMS)
def test_every_parameter_is_named_by_its_unit(name):
    suffixes = {suffix: unit for unit, (suffix, _) in units.NON_SI.items()}
    for f in dataclasses.fields(filters.get(name).Params):
        unit = f.metadata["unit"]
        assert unit in units.SI or unit in units.NON_SI, f"{name}.{f.name}: unknown unit {unit!r}"
        if unit in units.NON_SI:
            assert f.name.endswith(units.NON_SI[unit][0]), f"{name}.{f.name} is in {unit}: its name must say so"
        for suffix, other in suffixes.items():
            # (_g_per_s ends with _s, not _g: only a whole suffix counts)
            if f.name.endswith(suffix) and not any(f.name.endswith(s) for s in suffixes if len(s) > len(suffix)):
                assert unit == other, f"{name}.{f.name} ends with {suffix} but is in {unit!r}"
        assert f.metadata["help"] and not f.metadata["help"].startswith(f"{unit};"), f"{name}.{f.name}"


@pytest.mark.parametrize("name", [n for n in ALGORITHMS if issubclass(filters.get(n), driver.KernelFilter)])
def test_kernels_read_the_parameters_in_si_by_name(name):
    f = filters.create(name)
    packed = f.pack()[0]
    for field in dataclasses.fields(f.params):
        unit = field.metadata["unit"]
        want = units.to_si(float(getattr(f.params, field.name)), unit)
        assert packed[units.si_name(field.name, unit)] == pytest.approx(want, rel=1e-15), field.name


# -- state: named, saved, restored ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", [n for n in ALGORITHMS if issubclass(filters.get(n), driver.KernelFilter)])
def test_a_saved_state_continues_exactly(name):
    t, gyro, acc, in_flags = _hostile(7, n=400)
    dt = np.diff(t, prepend=t[0]) * 1e-9
    acc_ok, gyro_ok = (in_flags & ACC_SATURATED) == 0, (in_flags & GYRO_SATURATED) == 0
    first, later = slice(0, 200), slice(200, None)
    f = filters.create(name)
    f.run_batch(gyro[first], acc[first], dt[first], acc_ok[first], gyro_ok[first])
    state, saved_up = f.state, f.up
    assert list(driver.as_dict(state)) == list(f.STATE.names)  # named fields, printable
    rest = f.run_batch(gyro[later], acc[later], dt[later], acc_ok[later], gyro_ok[later])
    g = filters.create(name)
    g.load_state(state)
    np.testing.assert_allclose(g.up, saved_up, rtol=0, atol=1e-15)  # its outputs come with it
    again = g.run_batch(gyro[later], acc[later], dt[later], acc_ok[later], gyro_ok[later])
    np.testing.assert_array_equal(again.up, rest.up)
    np.testing.assert_array_equal(again.flags, rest.flags)
    with pytest.raises(ValueError, match="state dtype"):
        g.load_state(np.zeros(1, dtype=driver.state_dtype(("other", 3))))
