"""FIELD=VALUE overrides of config dataclasses (common.settings)."""
import argparse
from dataclasses import dataclass, field

import pytest

from common.settings import apply_settings, parse_assignment
from services.planner.config import PlannerConfig
from services.planner.optimizer import Algorithm
from services.sim.config import SimConfig


@dataclass(frozen=True)
class Inner:
    gain: float = 1      # a float field with an integer default
    count: int = 3
    name: str = "a"


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    on: bool = True
    offset: tuple = (0.0, 0.0, 0.0)
    limit: float | None = None

    def __post_init__(self):
        if self.inner.count < 0:
            raise ValueError("count must be >= 0")


def test_values_take_the_type_of_the_field():
    c = apply_settings(Outer(), ["inner.gain=2.5", "inner.count=7", "inner.name=b c", "on=false",
                                 "offset=1,2,3", "limit=4.5"])
    assert c.inner == Inner(2.5, 7, "b c")
    assert c.on is False and c.offset == (1.0, 2.0, 3.0) and c.limit == 4.5
    assert apply_settings(Outer(), ["on=YES"]).on is True
    assert apply_settings(Outer(), []) == Outer() and apply_settings(Outer(), None) == Outer()
    # later settings win; the input is not changed
    base = Outer()
    assert apply_settings(base, ["inner.count=1", "inner.count=2"]).inner.count == 2 and base.inner.count == 3


@pytest.mark.parametrize("item, match", [
    ("inner.count", "FIELD=VALUE"),
    ("=3", "FIELD=VALUE"),
    ("nope=1", "no field 'nope'"),
    ("inner.nope=1", "Inner has no field 'nope'"),
    ("inner=1", "group of settings"),
    ("on.x=1", "not inside a config"),
    ("inner.count=2.5", "expected an integer"),
    ("inner.gain=fast", "expected a number"),
    ("on=maybe", "expected true or false"),
    ("offset=1,x", "separated by commas"),
    ("inner.count=-1", "count must be >= 0"),       # the config's own validation
])
def test_bad_settings_name_the_setting(item, match):
    with pytest.raises(ValueError, match=match) as err:
        apply_settings(Outer(), [item])
    assert repr(item) in str(err.value)


def test_planner_and_sim_configs():
    p = apply_settings(PlannerConfig(), ["replan.hg_time=arrival", "replan.algorithm=ccsaq", "knot_refinement=2",
                                         "brake=off", "replan.box=0.5"])
    assert (p.replan.hg_time, p.replan.algorithm, p.knot_refinement, p.brake, p.replan.box) == \
        ("arrival", Algorithm.CCSAQ, 2, False, 0.5)
    with pytest.raises(ValueError, match="one of mma, lbfgs"):
        apply_settings(PlannerConfig(), ["replan.algorithm=newton"])
    with pytest.raises(ValueError, match="hg_time"):
        apply_settings(PlannerConfig(), ["replan.hg_time=soon"])
    assert apply_settings(SimConfig(), ["fpv_width=320"]).fpv_width == 320
    assert parse_assignment(" a.b = 3 ") == ("a.b", "3")


def test_the_planner_service_applies_its_set_options():
    from common.scenario import load_scenario
    from services.planner.node import make_core

    sc = load_scenario("short_course_changed")
    core = make_core(sc, argparse.Namespace(mode="non_hg", set=["replan.hg_time=arrival", "brake=false"]))
    assert core.config.replan.hg_time == "arrival" and core.config.brake is False
    assert core.config.mode.value == "non_hg"
    with pytest.raises(SystemExit) as exc:
        make_core(sc, argparse.Namespace(mode="htp", set=["replan.box=wide"]))
    assert exc.value.code == 2
