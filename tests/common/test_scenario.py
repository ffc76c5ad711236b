import math
import textwrap

import numpy as np
import pytest

from common.scenario import SCENARIO_DIR, ScenarioError, load_scenario

GOOD = """
name = "t"
[world]
size = [20.0, 10.0, 5.0]
[start]
position = [1.0, 1.0, 1.5]
[mission]
total_time_s = 5.0
[[gates]]
center = [10.0, 5.0, 1.5]
yaw_deg = 0.0
"""


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_a_minimal_file_loads_with_defaults(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.name == "t" and len(sc.gates) == 1 and sc.obstacles == ()
    g = sc.gates[0]
    assert g.inner == (1.6, 1.6) and g.frame == 0.2 and g.name == "gate1"
    assert sc.prior() is sc


@pytest.mark.parametrize("edit, field, reason", [
    (lambda s: s.replace("total_time_s = 5.0", ""), "mission.total_time_s", "missing"),
    (lambda s: s.replace("total_time_s = 5.0", "total_time_s = -1.0"), "mission.total_time_s", "> 0"),
    (lambda s: s.replace("total_time_s = 5.0", 'total_time_s = "fast"'), "mission.total_time_s", "number"),
    (lambda s: s.replace("position = [1.0, 1.0, 1.5]", "position = [1.0, 1.0]"), "start.position", "3 numbers"),
    (lambda s: s.replace("position = [1.0, 1.0, 1.5]", "position = [1.0, true, 1.0]"), "start.position", "numbers"),
    (lambda s: s.replace("position = [1.0, 1.0, 1.5]", "position = [1.0, 1.0, 9.0]"), "start.position", "outside"),
    (lambda s: s.replace("size = [20.0, 10.0, 5.0]", "size = [20.0, 0.0, 5.0]"), "world.size", "> 0"),
    (lambda s: s.replace("center = [10.0, 5.0, 1.5]", "center = [30.0, 5.0, 1.5]"), "gates[0].center", "outside"),
    (lambda s: s.replace("yaw_deg = 0.0", "yaw_deg = nan"), "gates[0].yaw_deg", "finite"),
    (lambda s: s + "inner = [1.6, -1.0]\n", "gates[0].inner", "> 0"),
    (lambda s: s.split("[[gates]]")[0], "gates", "at least one"),
    (lambda s: s + "[vehicle]\nwingspan = 2.0\n", "vehicle.wingspan", "unknown vehicle parameter"),
    (lambda s: s + "[vehicle]\nmass = 0\n", "vehicle.mass", "> 0"),
    (lambda s: s + '[[obstacles]]\nkind = "sphere"\ncenter = [5.0, 5.0, 1.0]\n', "obstacles[0].kind", "box, cylinder"),
    (lambda s: s + '[[obstacles]]\nkind = "box"\ncenter = [5.0, 5.0, 1.0]\n', "obstacles[0].size", "missing"),
    (lambda s: s + '[[obstacles]]\nkind = "cylinder"\ncenter = [5.0, 5.0, 1.0]\nheight = 2.0\n',
     "obstacles[0].radius", "missing"),
    (lambda s: 'prior = "nowhere.toml"\n' + s, "prior", "no such file"),
    (lambda s: "obstacles = 3\n" + s, "obstacles", "array"),
    (lambda s: s.replace("yaw_deg = 0.0", "yaw = 30.0"), "gates[0].yaw", "unknown field"),
    (lambda s: s.replace("[start]", "[start]\nheading_deg = 3.0"), "start.heading_deg", "unknown field"),
    (lambda s: "gravity = 9.81\n" + s, "gravity", "unknown field"),
    (lambda s: s + '[[obstacles]]\nkind = "box"\ncenter = [5.0, 5.0, 1.0]\nsize = [1.0, 1.0, 1.0]\nradius = 2.0\n',
     "obstacles[0].radius", "unknown field"),
    (lambda s: s.replace("[[gates]]", "[[gates]]\nname = 7"), "gates[0].name", "string"),
    (lambda s: "mission = 3\n" + s.replace("[mission]\ntotal_time_s = 5.0", ""), "mission", "table"),
])
def test_bad_files_are_rejected_naming_file_field_and_reason(tmp_path, edit, field, reason):
    path = write(tmp_path, edit(GOOD))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and reason in msg, msg


def test_invalid_toml_and_missing_files_are_clear(tmp_path):
    path = write(tmp_path, GOOD + "\nthis is = = not toml\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "absent.toml")


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


@pytest.mark.parametrize("name", sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
def test_bundled_scenarios_load(name):
    sc = load_scenario(name)
    assert sc.gates and np.all(sc.contains(np.array([g.center for g in sc.gates])))
    assert sc.prior().prior_path == sc.prior().path


def test_soccer_field_changes_are_those_of_the_paper():
    prior, changed = load_scenario("soccer_field"), load_scenario("soccer_field_changed")
    assert changed.prior().path == prior.path
    assert len(prior.gates) == len(changed.gates) == 10
    assert np.all(prior.world_size == [55.0, 40.0, 5.0])
    for i in (7, 8):   # gates 8 and 9: translated 1.5 - 3 m
        shift = np.linalg.norm(changed.gates[i].center - prior.gates[i].center)
        assert 1.5 <= shift <= 3.0 + 1e-9, (i, shift)
    for i in (5, 6):   # gates 6 and 7: rotated 30 - 45 degrees
        turn = abs(math.degrees(changed.gates[i].yaw - prior.gates[i].yaw))
        assert 30 - 1e-9 <= turn <= 45 + 1e-9, (i, turn)
    for i in (0, 1, 2, 3, 4, 9):
        assert np.allclose(changed.gates[i].center, prior.gates[i].center)
    assert len(changed.obstacles) >= 2 and not prior.obstacles


def test_with_total_time_validates():
    sc = load_scenario("short_course")
    assert sc.with_total_time(7.0).total_time_s == 7.0
    with pytest.raises(ScenarioError, match="positive"):
        sc.with_total_time(0.0)
