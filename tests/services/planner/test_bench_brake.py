"""``htp bench brake``: the table and its figures."""
import argparse

from services.planner import bench_brake


def test_the_table_has_a_row_per_course_with_no_fit_leaving_the_world(capsys):
    parser = argparse.ArgumentParser()
    bench_brake.add_arguments(parser)
    args = parser.parse_args(["--samples", "15", "--courses", "short_course_changed:10", "short_course:12",
                              "--no-tracking"])
    assert bench_brake.run(args) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| short")]
    assert [r.split("|")[1].strip() for r in rows] == ["short_course_changed T=10", "short_course T=12"]
    for row in rows:
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert float(cells[2]) == 0.0                      # left box %
        assert float(cells[3].split("/")[2]) < 5.0         # max mm before the switch
        assert float(cells[4]) < 1e-6                      # C3 at the switch


def test_measure_is_reproducible_from_its_seed():
    a = bench_brake.measure("short_course_changed", 10.0, 8, seed=3)
    b = bench_brake.measure("short_course_changed", 10.0, 8, seed=3)
    assert (a["before"] == b["before"]).all() and a["hold_p99"] == b["hold_p99"]


def test_bad_arguments_are_refused_with_the_reason(capsys):
    import pytest

    parser = argparse.ArgumentParser()
    bench_brake.add_arguments(parser)
    for bad in (["--samples", "0"], ["--courses", "short_course:-3"], ["--courses", "short_course:soon"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)
    assert "T must be a number" in capsys.readouterr().err
    assert bench_brake.run(parser.parse_args(["--samples", "2", "--courses", "no_such_course"])) == 2
    assert "no such scenario" in capsys.readouterr().out


def test_a_brake_flown_by_the_vehicle_stops_where_a_slow_onset_plans_it():
    """The sim's vehicle cannot follow an emergency stop's fast onset: it runs past the planned
    stop point by decimetres; with a slower onset the plan is where the vehicle stops."""
    v0, decel = 6.0, 13.0
    fast = bench_brake.track_brake(v0, decel, 0.1)
    slow = bench_brake.track_brake(v0, decel, 0.3)
    for r in (fast, slow):
        assert r["stop_m"] >= v0 ** 2 / (2 * decel) - 0.05       # no stop shorter than physics allows
        assert r["max_err_m"] >= r["overshoot_m"] >= -0.05
    assert slow["stop_m"] > fast["stop_m"]                       # the onset costs distance in the plan
    assert fast["overshoot_m"] > 0.25 and slow["overshoot_m"] < 0.06
    assert abs((fast["stop_m"] + fast["overshoot_m"]) - (slow["stop_m"] + slow["overshoot_m"])) < 0.3
