"""`htp replay --offline` on the shipped sessions: every recorded request is re-run against a
local PlannerCore rebuilt from the recording; the re-run is deterministic and mostly
reproduces the recorded replies (same status, nearby trajectories)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.recording import read_metadata, read_session
from common.scenario import load_scenario
from deploy.replay import offline_comparisons, trajectory_deviation

REPO = Path(__file__).resolve().parents[2]
SESSIONS = sorted((REPO / "tests/data").glob("*.mcap"))
pytestmark = [pytest.mark.timeout(240), pytest.mark.skipif(not SESSIONS, reason="no sessions in tests/data")]


def _factory(path):
    from deploy.replay import offline_core

    meta = read_metadata(path)
    scenario = load_scenario(meta["scenario"]).with_total_time(float(meta["total_time_s"]))
    return lambda: offline_core(scenario, meta["mode"])


@pytest.mark.parametrize("path", SESSIONS, ids=lambda p: p.stem)
def test_sessions_hold_what_replay_needs(path):
    meta = read_metadata(path)
    assert {"scenario", "mode", "pilot", "seed", "total_time_s"} <= set(meta)
    suffixes = {r.suffix().rsplit("/", 3)[0] if r.suffix().startswith("map/edf") else r.suffix()
                for r in read_session(path)}
    assert {"operator/click", "operator/request", "operator/reply", "sim/state", "map/edf",
            "planner/trajectory", "sim/event"} <= suffixes
    # every guided request carries its click's ray origin, so an offline re-run flies the
    # ray-following tail as the live planner did
    guided = [r.decode() for r in read_session(path, ("operator/request",))]
    guided = [q for q in guided if q.guidance is not None]
    assert guided and all(q.guidance_origin is not None for q in guided)


def test_offline_rerun_is_deterministic_and_reproduces_the_recording():
    path = SESSIONS[0]
    first = offline_comparisons(path, _factory(path))
    second = offline_comparisons(path, _factory(path))
    assert first and len(first) == len(second)
    assert [r.replayed_status for r in first] == [r.replayed_status for r in second]
    assert [r.replayed_segment for r in first] == [r.replayed_segment for r in second]
    compared = [r for r in first if r.compared]
    assert compared and all(r.replayed_status == "-" for r in first if not r.compared)
    same = [r for r in compared if r.same_status]
    assert len(same) >= 0.75 * len(compared)
    # The planner is tuned while sessions stay: a loose bound catches a broken rebuild of the
    # inputs (wrong start time, map, trajectory: metres), not a retuned optimizer (centimetres).
    devs = [r.max_deviation_m for r in same if r.max_deviation_m is not None]
    assert devs and np.median(devs) < 0.5


def test_trajectory_deviation_is_a_distance():
    from common.bspline import UniformBSpline

    ctrl = np.column_stack([np.linspace(0, 10, 12), np.zeros(12), np.ones(12)])
    a = UniformBSpline(0.0, 0.5, ctrl)
    b = UniformBSpline(0.0, 0.5, ctrl + [0.0, 0.3, 0.0])
    assert trajectory_deviation(a, a) == 0.0
    assert trajectory_deviation(a, b) == pytest.approx(0.3)


def test_closed_loop_replay_flies_the_recorded_scenario_with_its_clicks(monkeypatch, tmp_path):
    import argparse

    from deploy import fly, replay

    seen = {}

    def fake_fly(args):
        seen.update(vars(args))
        return {"finished": True, "scenario": "x", "mode": args.mode, "pilot": args.pilot, "deployment": "processes",
                "gates_passed": 3, "gates_total": 3, "collisions": 0, "replans": 0,
                "opt_ms": {"median": None}, "iterations": {"median": None}, "latency_ms": {}}

    monkeypatch.setattr(fly, "fly_processes", fake_fly)
    p = argparse.ArgumentParser()
    replay.add_arguments(p)
    path = SESSIONS[0]
    assert replay.run(p.parse_args([str(path), "--report", str(tmp_path / "r.json")])) == 0
    meta = read_metadata(path)
    assert seen["pilot"] == f"replay:{path}" and seen["scenario"] == meta["scenario"]
    assert seen["mode"] == meta["mode"] and seen["seed"] == int(meta["seed"])
    assert seen["total_time"] == float(meta["total_time_s"]) and not seen["lockstep"]
    assert seen["planner_set"] == []
    # against a planner variant: the settings reach the flight
    assert replay.run(p.parse_args([str(path), "--report", str(tmp_path / "r.json"),
                                    "--planner-set", "replan.hg_time=arrival"])) == 0
    assert seen["planner_set"] == ["replan.hg_time=arrival"]
    with pytest.raises(SystemExit) as exc:
        replay.run(p.parse_args([str(path), "--offline", "--planner-set", "replan.box=wide"]))
    assert exc.value.code == 2


def test_offline_replay_runs_a_planner_variant():
    from deploy.replay import offline_core

    scenario = load_scenario("short_course_changed")
    core = offline_core(scenario, "htp", ["replan.hg_time=arrival", "replan.quad_start=false"])
    assert core.config.replan.hg_time == "arrival" and core.config.replan.quad_start is False
    assert core.config.min_latency_s == 0.0     # the offline re-run's own margin stays
