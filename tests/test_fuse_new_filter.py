"""Adding a filter is one file and nothing else: this one, written here, is everywhere once registered."""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from imubus.evaluate import doc
from imubus.evaluate.cli import specs_from
from imubus_contract import frames
from imubus_fuse import attitude, cli, filters
from imubus_fuse.filters import driver
from imubus_fuse.filters.base import Params, param
from imubus_fuse.filters.geometry import kernel, norm3, quat_from_up


# -- the whole filter: parameters, state, three compiled functions, the wrapper and the class ----------------
@dataclass(frozen=True)
class LeakyParams(Params):
    """How fast the estimate follows the accelerometer."""

    tau_dps: float = param(90.0, unit="deg/s", gt=0.0,
                           help="the estimate turns towards the reading at most this fast")


LEAKY_STATE = driver.state_dtype(("up", 3))


@kernel
def _init(s, p, gyro, acc):
    n = norm3(acc[0], acc[1], acc[2])
    s.up[0], s.up[1], s.up[2] = acc[0] / n, acc[1] / n, acc[2] / n


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    if has_acc:  # a step of at most tau_dps·dt towards the reading; the gyro is ignored
        n = norm3(acc[0], acc[1], acc[2])
        k = min(1.0, p.tau * dt)  # p.tau is in rad/s: the kernel reads SI
        for i in range(3):
            s.up[i] += k * (acc[i] / n - s.up[i])
        m = norm3(s.up[0], s.up[1], s.up[2])
        for i in range(3):
            s.up[i] /= m
    return 0


@kernel
def _output(s, o):
    o.up[:] = s.up
    quat_from_up(s.up[0], s.up[1], s.up[2], o.q)
    o.bias[:] = 0.0


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, False)


class Leaky(driver.KernelFilter):
    """A test filter: up leaks towards the accelerometer reading, the gyro unused."""

    name = "test_leaky"
    Params = LeakyParams
    STATE = LEAKY_STATE
    _loop = _loop

    def fresh(self, s) -> None:
        s["up"][2] = 1.0


# ----------------------------------------------------------------------------------------------------------
@pytest.fixture
def registered():
    filters.register(Leaky)
    yield Leaky
    del filters.REGISTRY[Leaky.name]


def test_a_registered_filter_is_everywhere(registered):
    name = Leaky.name
    assert name in filters.names() and filters.get(name) is Leaky
    # The fuse service's options (live and offline) and its help take it, with its parameter in SI and deg/s.
    assert name in cli.algorithm_names("all")
    chosen = cli.configure(cli.build_parser().parse_args(["--algorithm", name, "--param", "tau_dps=45"]))
    assert chosen[0].params.tau_dps == 45.0 and chosen[0].pack()[0]["tau"] == pytest.approx(math.radians(45.0))
    assert "tau_dps=90.0 deg/s (> 0.0)" in cli.build_parser().format_help()
    # The evaluation and its documentation.
    (spec,) = specs_from(name, [f"{name}.tau_dps=180"])
    assert spec.params() == {"max_dt": 1.0, "tau_dps": 180.0}
    assert f"### {name}" in doc.render("| table |", "eval/results.md", {}, [])
    # It runs, and tracks a tilted accelerometer at its own pace.
    rng = np.random.default_rng(1)
    n = 500
    t = np.arange(n) * 0.01
    up_true = np.array([0.0, math.sin(0.5), math.cos(0.5)])
    acc = 9.81 * up_true + rng.normal(0, 0.3, (n, 3))
    acc[0] = [0.0, 0.0, 9.81]
    res = attitude.run(spec.make(), t, np.zeros((n, 3)), acc)
    assert math.degrees(frames.angle_between(res.up[-1], up_true)) < 2.0
    assert math.degrees(frames.angle_between(res.up[10], up_true)) > 10.0  # it leaks, it does not jump


def test_the_registry_wide_checks_hold_for_it(registered):
    import test_fuse_conformance as conformance
    import test_fuse_invariants as invariants
    import test_fuse_records as live

    name = Leaky.name
    invariants.test_hostile_input_is_counted_and_never_breaks_the_output(name)
    invariants.test_runner_outputs_are_unit_and_finite(name)
    invariants.test_reset_and_determinism(name)
    conformance.test_every_parameter_is_named_by_its_unit(name)
    conformance.test_kernels_read_the_parameters_in_si_by_name(name)
    conformance.test_a_saved_state_continues_exactly(name)
    for case in conformance._grid_for(name):
        conformance.test_run_batch_equals_update_at_the_parameters_bounds(name, case)
    for kind in ("clean", "faults", "restarts"):  # the live service's path, though it declares no _records
        live.test_fuse_equals_run_and_records_message_by_message(name, kind)
