"""Algorithm parameters from 'name=value' strings, validated against each Params dataclass."""

import dataclasses

import pytest

from imubus_fuse import filters
from imubus_fuse.filters import ParamError
from imubus_fuse.filters.starlino import StarlinoParams


@pytest.mark.parametrize("name", filters.names())
def test_defaults_round_trip_through_strings(name):
    cls = filters.get(name).Params
    defaults = cls()
    text = [f"{f.name}={getattr(defaults, f.name)}" for f in dataclasses.fields(cls)]
    assert cls.from_strings(text) == defaults
    assert "max_dt" in {f.name for f in dataclasses.fields(cls)}  # every filter has the base guard
    for f in dataclasses.fields(cls):
        assert f.metadata.get("help"), f"{name}.{f.name} has no help text"


def test_values_are_typed_by_the_defaults():
    p = StarlinoParams.from_strings(["w_gyro=5", " average_rate = yes ", "rz_threshold=0.2", "max_dt=2"])
    assert p == StarlinoParams(w_gyro=5.0, rz_threshold=0.2, average_rate=True, max_dt=2.0)
    assert isinstance(p.w_gyro, float)
    assert StarlinoParams.from_strings(["average_rate=False"]).average_rate is False


@pytest.mark.parametrize("items, message", [
    (["alpha=1"], r"unknown parameter 'alpha'; valid: max_dt, w_gyro, rz_threshold, average_rate"),
    (["w_gyro"], "not NAME=VALUE"),
    (["=3"], "not NAME=VALUE"),
    (["w_gyro=ten"], "w_gyro: 'ten' is not a float"),
    (["average_rate=maybe"], "average_rate: 'maybe' is not a boolean"),
    (["w_gyro=-1"], r"w_gyro=-1.0 is out of range: must be >= 0.0"),
    (["rz_threshold=1.5"], r"rz_threshold=1.5 is out of range: must be >= 0.0 and <= 1.0"),
    (["max_dt=0"], r"max_dt=0.0 is out of range: must be > 0.0"),
    (["w_gyro=nan"], "not a finite number"),
    (["w_gyro=inf"], "not a finite number"),
])
def test_bad_assignments_say_what_is_wrong(items, message):
    with pytest.raises(ParamError, match=message):
        StarlinoParams.from_strings(items)


def test_direct_construction_is_validated_too():
    with pytest.raises(ParamError, match="out of range"):
        StarlinoParams(w_gyro=-2.0)
    with pytest.raises(ParamError, match="not a bool"):
        StarlinoParams(average_rate="yes")
    with pytest.raises(ParamError, match="takes StarlinoParams"):
        filters.get("starlino")(filters.Params())


def test_create_applies_the_parameters():
    f = filters.create("starlino", ["w_gyro=5", "average_rate=true"])
    assert f.params.w_gyro == 5.0 and f.params.average_rate is True
