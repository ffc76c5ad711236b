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

    from deploy import replay

    seen = _fake_fly(monkeypatch)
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


def _fake_fly(monkeypatch):
    """Replace the process flight with one that records its arguments (returned dict)."""
    from deploy import fly

    seen = {}

    def fake(args):
        seen.update(vars(args))
        return {"finished": True, "scenario": "x", "mode": args.mode, "pilot": args.pilot, "deployment": "processes",
                "gates_passed": 3, "gates_total": 3, "collisions": 0, "replans": 0,
                "opt_ms": {"median": None}, "iterations": {"median": None}, "latency_ms": {}}

    monkeypatch.setattr(fly, "fly_processes", fake)
    return seen


def test_closed_loop_replay_flies_the_camera_the_clicks_were_made_on(monkeypatch, tmp_path, capsys):
    """A click's (u, v) is a direction only with its camera: the replay flies the recorded FPV
    lens; another one asked for is flown with a warning, as is a session that names none."""
    import argparse

    from common.recording import SessionWriter
    from deploy import replay

    seen = _fake_fly(monkeypatch)
    p = argparse.ArgumentParser()
    replay.add_arguments(p)
    path = SESSIONS[0]
    report = ["--report", str(tmp_path / "r.json")]
    assert read_metadata(path)["fpv_hfov_deg"] == "120.0"
    assert replay.run(p.parse_args([str(path), *report])) == 0
    assert seen["sim_set"] == ["fpv_hfov_deg=120"] and "warning" not in capsys.readouterr().err
    assert replay.run(p.parse_args([str(path), *report, "--sim-set", "fpv_hfov_deg=90"])) == 0
    assert seen["sim_set"] == ["fpv_hfov_deg=90"]
    assert "recorded with a 120 deg FPV lens, this flight's is 90 deg" in capsys.readouterr().err
    # a session from before the lens was recorded (90 deg then): flown as asked, with a warning
    old = tmp_path / "old.mcap"
    meta = {k: v for k, v in read_metadata(path).items() if k != "fpv_hfov_deg"}
    with SessionWriter(old, meta) as w:
        for m in read_session(path, ("operator/click",)):
            w.write(m.key, m.payload, m.log_time_ns)
    assert replay.run(p.parse_args([str(old), *report])) == 0
    assert seen["sim_set"] == [] and "names no FPV lens" in capsys.readouterr().err
    assert replay.run(p.parse_args([str(old), *report, "--sim-set", "fpv_hfov_deg=90"])) == 0
    assert "warning" not in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        replay.run(p.parse_args([str(path), *report, "--sim-set", "fpv_hfov_deg=200"]))
    assert exc.value.code == 2


def test_offline_replay_runs_a_planner_variant():
    from deploy.replay import offline_core

    scenario = load_scenario("short_course_changed")
    core = offline_core(scenario, "htp", ["replan.hg_time=arrival", "replan.quad_start=false"])
    assert core.config.replan.hg_time == "arrival" and core.config.replan.quad_start is False
    assert core.config.min_latency_s == 0.0     # the offline re-run's own margin stays


def test_htp_fly_warns_when_a_replayed_session_had_another_camera(monkeypatch, tmp_path, capsys):
    from deploy import fly

    seen = _fake_fly(monkeypatch)
    p = __import__("argparse").ArgumentParser()
    fly.add_arguments(p)
    args = ["--scenario", "short_course_changed", "--pilot", f"replay:{SESSIONS[0]}", "--report", str(tmp_path / "r.json")]
    assert fly.run(p.parse_args(args)) == 0 and seen["pilot"] == f"replay:{SESSIONS[0]}"
    assert "warning" not in capsys.readouterr().err
    assert fly.run(p.parse_args([*args, "--sim-set", "fpv_hfov_deg=100"])) == 0
    assert "recorded with a 120 deg FPV lens, this flight's is 100 deg" in capsys.readouterr().err
    # not a session at all: no warning from the lens check (the replay pilot reports the file)
    bad = tmp_path / "bad.mcap"
    bad.write_text("not an mcap file")
    assert fly.replay_camera_note(f"replay:{bad}", []) is None
    assert fly.replay_camera_note(f"replay:{tmp_path / 'missing.mcap'}", []) is None
    # a lens in the metadata that is no lens: a warning, the flight's own lens, no crash
    assert "is not a field of view" in fly.lens_note("wide", [])
    assert fly.lens_note("400", ["fpv_hfov_deg=120"]) is not None and fly.recorded_lens("400") is None


def test_offline_replay_of_a_session_without_requests_says_so_and_fails(tmp_path, capsys):
    """A lockstep session holds clicks but no replan requests and replies: --offline has
    nothing to compare, and says why instead of reporting "0 agree, 0 differ"."""
    import argparse

    from deploy import replay
    from deploy.lockstep import LockstepConfig, run_lockstep

    session = tmp_path / "lockstep.mcap"
    run_lockstep("short_course_changed", "htp", "synthetic", seed=2, session_path=session,
                 config=LockstepConfig(opt_delay=0.004, max_time_s=2.0))
    p = argparse.ArgumentParser()
    replay.add_arguments(p)
    assert replay.run(p.parse_args([str(session), "--offline", "--report", str(tmp_path / "r.json")])) == 2
    assert "holds no replan request with its reply" in capsys.readouterr().err
