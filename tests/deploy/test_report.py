"""Flight reports: the contract keys, statistics that follow the log, null where unmeasured."""
import json

import numpy as np
import pytest

from deploy.report import FlightLog, build_report, summary_line, write_report

CONTRACT_KEYS = {"scenario", "mode", "pilot", "seed", "deployment", "total_time_s", "mean_speed_mps", "finished",
                 "collided", "collisions", "gates_passed", "gates_total", "flight_time_s", "replans", "opt_ms",
                 "iterations", "latency_ms"}


def report_of(log, **kw):
    args = dict(scenario="short_course_changed", mode="htp", pilot="synthetic", seed=3, deployment="lockstep",
                total_time_s=10.0, mean_speed_mps=3.2, gates_total=3)
    args.update(kw)
    return build_report(log, **args)


def test_report_has_every_contract_key_and_nulls_when_nothing_was_measured():
    r = report_of(FlightLog())
    assert CONTRACT_KEYS <= set(r)
    assert set(r["opt_ms"]) == {"mean", "median", "p95", "max"} and all(v is None for v in r["opt_ms"].values())
    assert {"mean", "median"} <= set(r["iterations"]) and r["iterations"]["mean"] is None
    for name in ("click_to_reply", "depth_to_tile"):
        assert {"p50", "p95", "p99"} <= set(r["latency_ms"][name])
        assert r["latency_ms"][name]["p50"] is None
    assert r["finished"] is False and r["collided"] is False and r["replans"] == 0 and r["flight_time_s"] is None


def test_statistics_follow_the_log():
    log = FlightLog()
    rng = np.random.default_rng(0)
    opt = rng.uniform(1, 10, 50)
    for k, ms in enumerate(opt):
        log.replan(0.1 * k, "guidance", "ok", opt_ms=ms, iterations=k, evaluations=2 * k)
    log.replan(6.0, "guidance", "busy")                       # never ran: not a replan
    for ms in rng.uniform(0, 30, 200):
        log.latency("click_to_reply", ms)
    log.event(1.0, "gate_passed", 0)
    log.event(2.0, "gate_passed", 0)                          # counted once
    log.event(3.0, "collision", None, "pole")
    log.event(4.0, "gate_passed", 2)
    log.event(5.0, "finished")
    for k in range(100):
        log.sample(0.05 * k, [0.2 * k, 0, 1], [4.0, 0, 0])
    r = report_of(log)
    assert r["replans"] == 50 and r["replans_by_status"] == {"ok": 50, "busy": 1}
    assert r["opt_ms"]["mean"] == pytest.approx(opt.mean()) and r["opt_ms"]["max"] == pytest.approx(opt.max())
    assert r["opt_ms"]["median"] <= r["opt_ms"]["p95"] <= r["opt_ms"]["max"]
    assert r["iterations"]["median"] == pytest.approx(24.5)
    lat = r["latency_ms"]["click_to_reply"]
    assert lat["p50"] <= lat["p95"] <= lat["p99"] and lat["n"] == 200
    assert r["gates_passed"] == 2 and not r["all_gates"] and r["collided"] and r["collisions"] == 1
    assert r["finished"] and r["flight_time_s"] == 5.0
    assert r["path_length_m"] == pytest.approx(0.2 * 99)
    assert len(r["flown"]["t"]) <= 100


def test_bad_deployment_is_refused():
    with pytest.raises(ValueError):
        report_of(FlightLog(), deployment="cloud")


def test_written_json_reads_back_with_nulls(tmp_path):
    log = FlightLog()
    log.replan(0.0, "obstacle", "ok", opt_ms=float("nan"), costs={"total": float("inf")})
    log.replan(0.5, "obstacle", "infeasible", message="no collision-free span")
    r = report_of(log, extras={"note": np.float32(1.5), "mode": "overridden?"})
    path = write_report(r, tmp_path / "sub" / "flight.json")
    back = json.loads(path.read_text())
    assert back["mode"] == "htp" and back["note"] == 1.5
    assert back["replan_log"][0]["costs"]["total"] is None
    assert [x["message"] for x in back["replan_log"]] == ["", "no collision-free span"]
    assert CONTRACT_KEYS <= set(back)
    assert "gates 0/3" in summary_line(back)


def test_contact_depths_follow_the_signed_distance_until_the_vehicle_is_free():
    from deploy.report import contact_depths

    # a wall x <= 0 (signed distance = x); the vehicle comes in to x = -0.3 and back out
    t = np.arange(0.0, 2.0, 0.01)
    x = np.abs(t - 1.0) * 1.0 - 0.3                  # 0.7 at t = 0, -0.3 at t = 1, 0.69 at the end
    p = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    t_hit = float(t[np.argmax(x < 0.2)])              # the referee's event: closer than the 0.2 m radius
    [c] = contact_depths(t, p, [t_hit], lambda q: q[:, 0], radius=0.2)
    assert c["deepest_m"] == pytest.approx(-0.3) and c["overlap_m"] == pytest.approx(0.5)
    # in contact from x < 0.2 (t = 0.51) until x > 0.25 on the way out (t = 1.55, 1.56)
    assert c["duration_s"] == pytest.approx(1.05, abs=0.015)
    # a graze: the centre stays outside
    [g] = contact_depths(t, p + [0.4, 0, 0], [t_hit + 0.4], lambda q: q[:, 0], radius=0.2)
    assert g["deepest_m"] == pytest.approx(0.1) and g["overlap_m"] == pytest.approx(0.1)
    # nothing flown after the event: unknown, not zero
    [u] = contact_depths(t, p, [5.0], lambda q: q[:, 0], radius=0.2)
    assert u["deepest_m"] is None and u["duration_s"] is None


def test_the_surface_hit_is_read_from_the_referees_collision_detail():
    from deploy.report import surface_hit

    assert surface_hit("hit obstacle0:cylinder (clearance 0.187 m < radius 0.2 m)") == "hit obstacle0"
    assert surface_hit("hit gate6 (clearance 0.196 m < radius 0.2 m)") == "hit gate6"
    assert surface_hit("hit floor") == "hit floor"
    assert surface_hit("") == "collision"
