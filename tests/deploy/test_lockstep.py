"""Lockstep flights: every core wired in one process (the integration test of the cores)."""
import json
import time

import numpy as np
import pytest

from deploy.lockstep import LockstepConfig, run_lockstep

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def htp_flight():
    return run_lockstep("short_course_changed", "htp", "synthetic", seed=0)


@pytest.fixture(scope="module")
def fixed_delay_flight():
    """The same flight with the optimizer's delay fixed (4 ms): it repeats exactly whatever the
    machine's load, so its outcome can be asserted.  With the measured delay the outcome follows
    the load (2026-12-12: seeds 1 and 6 grazed a gate frame at load ~7, not at ~4)."""
    return run_lockstep("short_course_changed", "htp", "synthetic", seed=0, config=LockstepConfig(opt_delay=0.004))


def test_htp_flight_of_the_changed_short_course_passes_every_gate_without_collision(fixed_delay_flight):
    r = fixed_delay_flight
    assert r["deployment"] == "lockstep" and r["mode"] == "htp" and r["pilot"] == "synthetic"
    events = [(e["kind"], e["gate"]) for e in r["events"]]
    assert r["collisions"] == 0 and not r["collided"], events
    assert r["gates_passed"] == r["gates_total"] == 3, events
    assert r["finished"], events
    assert r["clicks"] > 0 and r["replans"] > 0
    assert r["replans_by_reason"].get("guidance", 0) > 0
    assert r["latency_ms"]["click_to_reply"]["p50"] is not None


def test_a_new_trajectory_takes_effect_only_after_its_measured_optimization_time(htp_flight):
    applied = [x for x in htp_flight["replan_log"] if x["status"] == "ok"]
    assert applied
    for x in applied:
        assert x["applied_t"] == pytest.approx(x["t"] + x["opt_ms"] / 1e3, abs=1e-9)


def test_the_planners_safety_stops_are_logged_and_counted(htp_flight):
    log = htp_flight["replan_log"]
    counters = htp_flight["counters"]
    brakes = [x for x in log if x["reason"] == "brake"]
    assert counters.get("brakes", 0) == len(brakes)
    assert counters.get("resumes", 0) == sum(x["reason"] == "resume" for x in log) <= len(brakes)
    # a brake is an infeasible replan that still hands the vehicle a (braking) trajectory
    assert all(x["status"] == "infeasible" and x["applied_t"] is not None for x in brakes)
    # each says why, as the planner's log does
    assert all("brake:" in x["message"] for x in brakes)
    assert all(x["message"] for x in log if x["status"] == "infeasible")


def test_clicks_are_cast_from_the_frames_they_were_made_on(htp_flight):
    session = htp_flight["session"]
    assert session["clicks"] and all(c["frame_seq"] is not None for c in session["clicks"])
    # every accepted click produced exactly one guidance point
    assert [g["click_seq"] for g in session["guidance"]] == [c["seq"] for c in session["clicks"]]


def test_runs_are_reproducible_when_the_delay_is_fixed():
    cfg = LockstepConfig(opt_delay="none", max_time_s=3.0)
    a = run_lockstep("short_course_changed", "htp", "synthetic", seed=5, config=cfg)
    b = run_lockstep("short_course_changed", "htp", "synthetic", seed=5, config=cfg)
    assert a["click_log"] == b["click_log"] and a["events"] == b["events"]
    np.testing.assert_array_equal(np.array(a["flown"]["p"]), np.array(b["flown"]["p"]))
    assert a["clicks"] > 0


def test_non_hg_has_no_person_in_the_loop():
    r = run_lockstep("short_course_changed", "non_hg", "synthetic", seed=0,
                     config=LockstepConfig(max_time_s=4.0))
    assert r["pilot"] == "none" and r["clicks"] == 0
    assert set(r["replans_by_reason"]) <= {"obstacle", "brake", "resume"}   # the planner's own replans only
    assert r["latency_ms"]["click_to_reply"]["p50"] is None


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        run_lockstep("short_course_changed", "autopilot")
    with pytest.raises(ValueError):
        run_lockstep("short_course_changed", "htp", "console")
    with pytest.raises(ValueError):
        LockstepConfig(opt_delay="sometimes")


def test_planner_settings_configure_the_default_planner(monkeypatch):
    import services.planner.core as core_module

    seen, clocks = [], []

    class Recording(core_module.PlannerCore):
        def __init__(self, scenario, config=core_module.PlannerConfig(), **kwargs):
            seen.append(config)
            clocks.append(kwargs.get("brake_clock"))
            super().__init__(scenario, config, **kwargs)

    monkeypatch.setattr(core_module, "PlannerCore", Recording)
    cfg = LockstepConfig(max_time_s=1.0, planner_settings=("replan.hg_time=arrival", "brake=false"),
                         sim_settings=("fpv_width=320",))
    r = run_lockstep("short_course_changed", "htp", "synthetic", seed=0, config=cfg)
    assert r["sim_time_s"] > 0
    assert seen and seen[0].replan.hg_time == "arrival" and seen[0].brake is False
    assert seen[0].mode.value == "htp"
    # the brake's switch is charged with its decision's wall time, unless the delays are fixed
    assert clocks[0] is time.perf_counter
    run_lockstep("short_course_changed", "htp", "synthetic", seed=0,
                 config=LockstepConfig(max_time_s=0.5, opt_delay=0.004))
    assert clocks[1] is core_module.frozen_clock and seen[1].min_latency_s >= 0.004
    with pytest.raises(ValueError, match="no field 'nope'"):
        run_lockstep("short_course_changed", "htp", config=LockstepConfig(planner_settings=("nope=1",)))
    with pytest.raises(ValueError, match="planner_factory"):
        run_lockstep("short_course_changed", "htp", config=LockstepConfig(planner_settings=("brake=false",)),
                     planner_factory=lambda sc: core_module.PlannerCore(sc))


def test_operator_and_pilot_settings_configure_the_lockstep_s_operator_and_synthetic_pilot(monkeypatch):
    import services.operator.core as operator_core
    import services.operator.pilot as pilot_module

    seen = {}

    class Operator(operator_core.OperatorCore):
        def __init__(self, config=operator_core.OperatorConfig(), world_size=None):
            seen["operator"] = config
            super().__init__(config, world_size)

    class Pilot(pilot_module.SyntheticPilot):
        def __init__(self, seed, config=pilot_module.PilotConfig(), n_gates=None):
            seen["pilot"] = config
            super().__init__(seed, config, n_gates)

    monkeypatch.setattr(operator_core, "OperatorCore", Operator)
    monkeypatch.setattr(pilot_module, "SyntheticPilot", Pilot)
    cfg = LockstepConfig(max_time_s=0.5, operator_settings=("guidance.t_pred=1.5", "frame_ring=8"),
                         pilot_settings=("pixel_noise_px=6", "reaction_delay_s=0.5,0.9"))
    run_lockstep("short_course_changed", "htp", "synthetic", seed=0, config=cfg)
    assert seen["operator"].guidance.t_pred == 1.5 and seen["operator"].frame_ring == 8
    assert seen["operator"].mode == "htp"
    assert seen["pilot"].pixel_noise_px == 6.0 and seen["pilot"].reaction_delay_s == (0.5, 0.9)
    for bad, match in ((dict(operator_settings=("guidance.t_pred=0",)), "OperatorConfig"),
                       (dict(pilot_settings=("nope=1",)), "PilotConfig")):
        with pytest.raises(ValueError, match=match):
            run_lockstep("short_course_changed", "htp", config=LockstepConfig(**bad))


@pytest.mark.parametrize("flag, item", [("--planner-set", "replan.hg_time=soon"), ("--sim-set", "fpv_width=wide"),
                                        ("--operator-set", "guidance.edge_ray=0.7"),
                                        ("--pilot-set", "pixel_noise_px=loud")])
@pytest.mark.parametrize("lockstep", [True, False])
def test_htp_fly_refuses_a_bad_setting_before_anything_starts(tmp_path, capsys, flag, item, lockstep):
    from services.cli import main

    report = tmp_path / "r.json"
    with pytest.raises(SystemExit) as exc:
        main(["fly", "--scenario", "short_course_changed", "--report", str(report), flag, item,
              *(["--lockstep"] if lockstep else [])])
    assert exc.value.code == 2 and item in capsys.readouterr().err
    assert not report.exists() and not (tmp_path / "r-logs").exists()


@pytest.mark.parametrize("option", [["--record-exclude", "sim/state"], ["--connect", "tcp/127.0.0.1:7447"],
                                    ["--rtf", "0.5"]])
def test_htp_fly_lockstep_refuses_what_only_the_process_deployment_does(tmp_path, capsys, option):
    from services.cli import main

    report = tmp_path / "r.json"
    with pytest.raises(SystemExit) as exc:
        main(["fly", "--scenario", "short_course_changed", "--lockstep", "--report", str(report), *option])
    assert exc.value.code == 2 and option[0] in capsys.readouterr().err
    assert not report.exists()


def test_a_flight_through_the_pole_is_one_collision_with_its_depth_in_the_report(htp_flight, tmp_path):
    # the planner made blind (a 5 cm sensing range, no brake): the vehicle flies the prior's
    # reference straight through the new pole (radius 0.3 m); the flight is also recorded
    from common.recording import read_metadata, read_session
    from deploy.explain import explain_session

    session = tmp_path / "blind.mcap"
    r = run_lockstep("short_course_changed", "non_hg", "none", seed=0, session_path=session,
                     config=LockstepConfig(max_time_s=5.0, opt_delay="none",
                                           planner_settings=("sensing_range=0.05", "brake=false")))
    assert r["collisions"] == 1, r["events"]      # entry and exit face are one contact
    [c] = r["contacts"]
    assert "obstacle0" in next(e["detail"] for e in r["events"] if e["kind"] == "collision")
    assert c["deepest_m"] == pytest.approx(-0.3, abs=0.02)        # through the pole's axis
    assert r["max_overlap_m"] == pytest.approx(c["overlap_m"]) == pytest.approx(0.2 - c["deepest_m"])
    assert 0.1 < c["duration_s"] < 0.5
    # a report lists one contact per collision
    assert len(htp_flight["contacts"]) == htp_flight["collisions"]

    # the recording holds what htp explain needs, on the sim's clock
    meta = read_metadata(session)
    assert meta["deployment"] == "lockstep" and meta["scenario"] == "short_course_changed" and meta["mode"] == "non_hg"
    assert float(meta["fpv_hfov_deg"]) == 120.0          # the camera its clicks (none here) would be cast with
    kinds = {}
    for rec in read_session(session):
        stream = "map/edf" if rec.suffix().startswith("map/edf") else rec.suffix()
        kinds[stream] = kinds.get(stream, 0) + 1
    assert kinds["sim/state"] == pytest.approx(100 * r["sim_time_s"], abs=2)      # every state, 100 Hz
    assert kinds["map/edf"] == r["counters"]["tiles"]
    assert kinds["planner/trajectory"] == 1 + sum(x["applied_t"] is not None for x in r["replan_log"])
    assert kinds["planner/log"] == len(r["replan_log"]) and kinds["sim/event"] == len(r["events"])
    [why] = explain_session(session)
    assert why.t == pytest.approx(c["t"]) and why.deepest == pytest.approx(c["deepest_m"], abs=1e-6)
    assert why.seen_before_s is not None and why.seen_before_s < 1.0    # the pole, seen with the map's eyes
    # the map had the pole with room to stop (2.2 m to go, a stop from 4.8 m/s takes 1.6 m): the
    # blinded planner, not the sensing, flew into it
    assert why.tracking_error < 0.05 and why.verdict.startswith("seen in time")
    assert why.seen_path_m > why.stop_m > 1.0


def test_a_recorded_lockstep_session_holds_the_clicks_and_replays_to_the_same_flight(tmp_path):
    """The session of a lockstep flight with the synthetic pilot holds its clicks and guidance
    points (as the process deployment's recorder does), so ``replay:SESSION`` re-flies it: with the
    optimizer's delay fixed, sample for sample -- a bench's sessions can be flown again against a
    planner variant."""
    from common import messages as msgs
    from common.recording import read_session

    session = tmp_path / "htp.mcap"
    cfg = LockstepConfig(opt_delay=0.004, max_time_s=6.0)
    a = run_lockstep("short_course_changed", "htp", "synthetic", seed=2, config=cfg, session_path=session)
    clicks = [rec.decode() for rec in read_session(session, ("operator/click",))]
    guidance = [rec.decode() for rec in read_session(session, ("operator/guidance",))]
    assert len(clicks) == len(a["click_log"]) >= 3
    assert [(c.seq, c.t, c.u, c.v, c.frame_seq) for c in clicks] == \
        [(k["seq"], k["t"], k["u"], k["v"], k["frame_seq"]) for k in a["click_log"]]
    assert all(isinstance(c, msgs.Click) and isinstance(g, msgs.Guidance) for c, g in zip(clicks, guidance))
    used = [r["guidance"] for r in a["replan_log"] if r["reason"] == "guidance" and r["status"] != "busy"]
    by_click = {g.click_seq: g.p for g in guidance}
    assert set(by_click) == {c.seq for c in clicks}          # every click here became a guidance point
    assert all(any(np.allclose(u, p) for p in by_click.values()) for u in used)

    b = run_lockstep("short_course_changed", "htp", f"replay:{session}", seed=2, config=cfg)
    assert b["pilot"].startswith("replay") and b["clicks"] == a["clicks"]
    assert np.array_equal(np.array(b["flown"]["p"]), np.array(a["flown"]["p"]))
    # the flight report's click log replays the same way
    report = tmp_path / "htp.json"
    report.write_text(json.dumps(a))
    c = run_lockstep("short_course_changed", "htp", f"replay:{report}", seed=2, config=cfg)
    assert np.array_equal(np.array(c["flown"]["p"]), np.array(a["flown"]["p"]))


def test_a_map_delay_holds_every_tile_back_that_long(tmp_path):
    """``map_delay_s``: the tiles of a depth frame reach the planner (and the recording) that
    many sim seconds after the frame, the process deployment's depth -> planner latency."""
    from common import messages as msgs
    from common.recording import read_session

    def lags(delay):
        session = tmp_path / f"d{delay}.mcap"
        run_lockstep("short_course_changed", "non_hg", "none", seed=0, session_path=session,
                     config=LockstepConfig(max_time_s=2.0, opt_delay="none", map_delay_s=delay))
        # (when it was applied: its stamp on the recording's clock, s; its depth frame's time, s)
        return [(tile.stamp_ns / 1e9, tile.t) for tile in (msgs.decode(msgs.EdfTile, rec.payload)
                                                           for rec in read_session(session)
                                                           if rec.suffix().startswith("map/edf"))]

    now, late = lags(0.0), lags(0.25)
    assert now and late and len(late) <= len(now)
    t0 = now[0][0] - now[0][1]                          # the recording's clock origin, s
    assert all(abs((s - t0) - t) < 0.02 for s, t in now)          # applied at the frame's time
    assert all(0.23 < (s - t0) - t < 0.27 for s, t in late)       # a quarter of a second later
    with pytest.raises(ValueError, match="map_delay_s"):
        LockstepConfig(map_delay_s=-0.1)
