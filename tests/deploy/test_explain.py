"""`htp explain`: collisions of a recorded session explained from the recording itself.

The sessions are written here, message by message, so every fact is known: the vehicle
flies along x past the pole of short_course_changed (centre (17, 5.33), radius 0.3 m) on
short_course_changed, 0.15 m from its surface (the vehicle's radius is 0.2 m)."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from common import messages as m
from common.bspline import UniformBSpline
from common.edf import TileLayout, TileUpdate
from common.recording import SessionWriter
from deploy import explain
from services.planner.core import stop_warp

POLE = np.array([17.0, 5.33])
POLE_R = 0.3
WALL0 = 1_800_000_000_000_000_000   # ns, wall clock of sim t = 0
Y_GRAZE = POLE[1] + POLE_R + 0.15   # 0.15 m from the pole: inside the 0.2 m radius


def _line(y: float) -> UniformBSpline:
    """A straight flight along x at height 1.5 m, 4 m/s, x = 12.5 at t = 0."""
    n, dt = 20, 0.25
    i = np.arange(n) - 2.5                           # the quintic's valid domain starts at t0
    ctrl = np.column_stack([13.0 + 1.0 * i, np.full(n, y), np.full(n, 1.5)])
    return UniformBSpline(0.0, dt, ctrl)


def _pole_tile(t: float) -> m.EdfTile:
    """The tile holding the pole's near side at the flight's height: distance to its surface."""
    layout = TileLayout(0.05, 32, (0.0, 0.0, 0.0))
    index = tuple(int(k) for k in layout.tile_of_point(np.array([17.0, Y_GRAZE, 1.5])))
    c = layout.tile_voxel_centers(index)
    d = np.clip(np.hypot(c[..., 0] - POLE[0], c[..., 1] - POLE[1]) - POLE_R, 0.0, 1.0).astype(np.float32)
    return m.EdfTile.of(TileUpdate(index, 1, d), layout, 1.0, t=t)


def _write(path, traj_y: float, state_y: float, tile_t: tuple[float, float] | None, replans=(), x_hit=17.0,
           state_a=(0.0, 0.0, 0.0), guidance=()):
    """A session: the trajectory at t = 0, states at 100 Hz (acceleration ``state_a``), the pole's
    tile (depth frame time, receive time) if given, planner logs (t, reason, status[, guidance
    point]), the operator's guidance points (t, (x, y, z)), the collision at x = ``x_hit``."""
    traj = _line(traj_y)
    ts = np.arange(0.0, 1.5, 0.01)
    tc = float(np.interp(x_hit, traj(ts)[:, 0], ts))

    def put(w, msg, t_rx):
        w.write(f"htp/ex/{msg.key_suffix if isinstance(msg, m.EdfTile) else msg.KEY}", m.encode(msg),
                WALL0 + int(round(t_rx * 1e9)))

    with SessionWriter(path, {"scenario": "short_course_changed"}) as w:
        put(w, m.TrajectoryMsg(t=0.0, seq=0, trajectory=traj, reason=m.TrajectoryReason.INITIAL), 0.0)
        items = [(t, m.State(t=t, p=traj(t) + np.array([0.0, state_y - traj_y, 0.0]), v=traj(t, 1), a=np.asarray(state_a, float),
                             q=np.array([1.0, 0, 0, 0]), w=np.zeros(3), seq=k)) for k, t in enumerate(ts)]
        if tile_t is not None:
            items.append((tile_t[1], _pole_tile(tile_t[0])))
        items += [(r[0], m.PlannerLog(t=r[0], seq=k, reason=r[1], status=r[2], opt_ms=9.0, message=f"said {k}",
                                      guidance=None if len(r) < 4 else np.asarray(r[3], float)))
                  for k, r in enumerate(replans)]
        items += [(t, m.Guidance(t=t, seq=k, p=np.asarray(point, float), click_seq=k))
                  for k, (t, point) in enumerate(guidance)]
        items.append((tc, m.Event(t=tc, kind=m.EventKind.COLLISION, detail="hit obstacle0:cylinder")))
        for t_rx, msg in sorted(items, key=lambda x: x[0]):
            put(w, msg, t_rx)
    return tc


def test_a_surface_mapped_before_the_collision_is_reported_with_its_lead_time_and_the_replans_after_it(tmp_path):
    path = tmp_path / "late.mcap"
    tc = _write(path, Y_GRAZE, Y_GRAZE, tile_t=(0.40, 0.46), replans=[(0.3, "guidance", "ok"),
                                                                       (0.5, "obstacle", "infeasible")])
    [c] = explain.explain_session(path)
    assert c.radius == pytest.approx(0.2)
    assert c.position[0] == pytest.approx(17.0, abs=0.05) and c.position[1] == pytest.approx(Y_GRAZE)
    assert c.seen_depth_t == pytest.approx(0.40) and c.seen_received_t == pytest.approx(0.46, abs=0.011)
    assert c.seen_before_s == pytest.approx(tc - 0.46, abs=0.011)
    assert c.tracked_seq == 0 and c.tracking_error == pytest.approx(0.0, abs=1e-6)
    [look] = c.trajectories
    assert look.clearance_true == pytest.approx(0.15, abs=0.01)   # the pole's mesh is a 32-gon
    assert look.map_said == pytest.approx(1.0)                     # nothing in the map when it came
    # 0.54 s at 4 m/s: 2.2 m of path to go, more than the 1.2 m the planner's brake needs from 4 m/s
    assert c.seen_speed == pytest.approx(4.0, abs=0.01)
    assert c.seen_path_m == pytest.approx(4.0 * (tc - 0.46), abs=0.05)
    assert c.stop_m == pytest.approx(4.0 * stop_warp(4.0, 9.0, 0.15)[1][-1]) and 1.1 < c.stop_m < 1.3
    assert c.verdict.startswith("seen in time") and "more than the 1.2 m a stop from 4.0 m/s takes" in c.verdict
    assert "obstacle infeasible" in c.verdict and "guidance ok" not in c.verdict   # only replans after it
    assert [(r.status, r.message) for r in c.replans] == [("ok", "said 0"), ("infeasible", "said 1")]
    assert "said 1" in explain.report([c]) and "said 0" in explain.report([c])   # each with its account
    assert c.deepest == pytest.approx(0.15, abs=0.01)          # a graze: the centre stayed outside
    assert 0.0 < c.contact_s < 0.5


def test_a_surface_mapped_with_less_path_to_go_than_a_stop_takes_was_seen_late(tmp_path):
    path = tmp_path / "too_late.mcap"
    tc = _write(path, Y_GRAZE, Y_GRAZE, tile_t=(0.85, 0.90), replans=[(0.95, "obstacle", "infeasible")])
    [c] = explain.explain_session(path)
    assert c.seen_path_m == pytest.approx(4.0 * (tc - 0.90), abs=0.05) and c.seen_path_m < c.stop_m
    assert c.verdict.startswith("seen late") and "less than the 1.2 m a stop from 4.0 m/s takes" in c.verdict
    assert explain.verdict_kind(c) == "seen late"


def test_a_flight_through_the_pole_is_one_contact_that_went_inside(tmp_path):
    path = tmp_path / "through.mcap"
    _write(path, POLE[1], POLE[1], tile_t=None, x_hit=POLE[0] - POLE_R - 0.2)   # through the pole's axis
    [c] = explain.explain_session(path)
    assert c.deepest == pytest.approx(-POLE_R, abs=0.025)   # states 4 cm apart
    # the trajectory flown runs through the pole: its clearance is negative, so no "tracking"
    [look] = c.trajectories
    assert look.clearance_true == pytest.approx(-POLE_R, abs=0.01)   # through the axis (unsigned: 0 at a face)
    assert not c.verdict.startswith("tracking")
    # touching from 0.2 m before the surface to 0.25 m after it: (0.2 + 0.6 + 0.25) m at 4 m/s
    assert c.contact_s == pytest.approx(1.05 / 4.0, abs=0.03)


def test_a_trajectory_that_cleared_the_surface_makes_it_a_tracking_error(tmp_path):
    path = tmp_path / "track.mcap"
    _write(path, traj_y=POLE[1] + POLE_R + 0.45, state_y=Y_GRAZE, tile_t=(0.1, 0.12), state_a=(0.0, -4.0, 0.0))
    [c] = explain.explain_session(path)
    assert c.tracking_error == pytest.approx(0.30, abs=1e-3)
    assert c.trajectories[0].clearance_true == pytest.approx(0.45, abs=0.01)
    assert c.verdict.startswith("tracking")
    # the reference flies straight (no acceleration, no jerk); the states say the vehicle accelerated
    assert c.accel_lag == pytest.approx(4.0, abs=1e-6) and c.ref_jerk == pytest.approx(0.0, abs=1e-6)
    assert c.t - explain.LAG_WINDOW_S - 0.01 <= c.accel_lag_t <= c.t
    assert "trailed the reference's by up to 4.0 m/s^2" in c.verdict


def _write_on_course(path, first: UniformBSpline, sent: dict) -> float:
    """A session whose vehicle flies ``first`` exactly; ``sent`` {state index: TrajectoryMsg}
    goes out beside those states.  Returns the collision time (x = 17 m)."""
    ts = np.arange(0.0, 1.5, 0.01)
    tc = float(np.interp(17.0, first(ts)[:, 0], ts))
    with SessionWriter(path, {"scenario": "short_course_changed"}) as w:
        def put(msg, t_rx):
            w.write(f"htp/ex/{msg.KEY}", m.encode(msg), WALL0 + int(round(t_rx * 1e9)))
        put(m.TrajectoryMsg(t=0.0, seq=0, trajectory=first, reason=m.TrajectoryReason.INITIAL), 0.0)
        for k, t in enumerate(ts):
            put(m.State(t=t, p=first(t), v=first(t, 1), a=np.zeros(3), q=np.array([1.0, 0, 0, 0]), w=np.zeros(3),
                        seq=k), t)
            if k in sent:
                put(sent[k], t)
            if abs(t - tc) < 0.005:
                put(m.Event(t=tc, kind=m.EventKind.COLLISION, detail="hit obstacle0:cylinder"), t)
    return tc


def test_a_trajectory_is_in_force_from_its_switch_time_not_from_its_receipt(tmp_path):
    """A trajectory received at t = 0.1 s with t_apply = 1.4 s: the collision (t ~ 1.1 s)
    happened on the first one, 0.30 m off the second's line but on the first's."""
    path = tmp_path / "switch.mcap"
    tc = _write_on_course(path, _line(Y_GRAZE), {10: m.TrajectoryMsg(t=0.1, seq=1, trajectory=_line(Y_GRAZE + 0.3),
                                                                       t_apply=1.4)})
    [c] = explain.explain_session(path)
    assert tc < 1.4 and c.tracked_seq == 0 and c.tracking_error == pytest.approx(0.0, abs=1e-3)


def test_a_pending_switch_superseded_before_its_time_never_takes_effect(tmp_path):
    """Trajectory 1 (t_apply 1.0 s) is followed at 0.2 s by trajectory 2 (at once): the vehicle
    drops 1 and flies 2, as SimCore does; the collision is judged on 2."""
    path = tmp_path / "superseded.mcap"
    bent = _line(Y_GRAZE + 0.6)
    bent = bent.replace_ctrl(0, bent.ctrl + np.outer(np.arange(bent.n_ctrl) ** 2 * 0.05, [0.0, 1.0, 0.0]))
    tc = _write_on_course(path, _line(Y_GRAZE), {
        10: m.TrajectoryMsg(t=0.1, seq=1, trajectory=bent, t_apply=1.0),
        20: m.TrajectoryMsg(t=0.2, seq=2, trajectory=_line(Y_GRAZE + 0.3))})
    [c] = explain.explain_session(path)
    assert tc > 1.0 and c.tracked_seq == 2 and c.tracking_error == pytest.approx(0.3, abs=1e-3)
    # the reference in force was straight all along (the bent one never took over): no lag
    assert np.linalg.norm(bent(1.05, 2)) > 1.0 and c.accel_lag == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("tile_t", [None, (1.3, 1.35)])
def test_a_surface_not_in_the_map_before_the_collision_is_unseen(tmp_path, tile_t):
    path = tmp_path / "unseen.mcap"
    _write(path, Y_GRAZE, Y_GRAZE, tile_t=tile_t)
    [c] = explain.explain_session(path)
    assert c.seen_before_s is None
    assert c.verdict.startswith("unseen")


def _args(session, **kw):
    p = argparse.ArgumentParser()
    explain.add_arguments(p)
    return p.parse_args([str(session)] + [x for k, v in kw.items() for x in (f"--{k}", str(v))])


def test_the_command_prints_writes_json_and_refuses_bad_input(tmp_path, capsys):
    path = tmp_path / "late.mcap"
    _write(path, Y_GRAZE, Y_GRAZE, tile_t=(0.40, 0.46))
    out = tmp_path / "x.json"
    assert explain.run(_args(path, json=out)) == 0
    text = capsys.readouterr().out
    assert "collision 1 at t=" in text and "seen in time" in text and "hit obstacle0:cylinder" in text
    rows = json.loads(out.read_text())
    assert len(rows) == 1 and rows[0]["seen_depth_t"] == pytest.approx(0.40)

    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file")
    assert explain.run(_args(garbage)) == 2
    assert explain.run(_args(tmp_path / "missing.mcap")) == 2
    assert explain.run(_args(path, window=-1)) == 2
    err = capsys.readouterr().err
    assert err.count("htp explain:") == 3

    clean = tmp_path / "clean.mcap"
    with SessionWriter(clean, {"scenario": "short_course_changed"}) as w:
        st = m.State(t=0.0, p=np.array([3.0, 3.0, 1.5]), v=np.zeros(3), a=np.zeros(3), q=np.array([1.0, 0, 0, 0]),
                     w=np.zeros(3))
        w.write("htp/ex/sim/state", m.encode(st), WALL0)
    assert explain.run(_args(clean)) == 0
    assert "no collision" in capsys.readouterr().out


def test_several_sessions_are_each_explained_and_their_verdicts_counted(tmp_path, capsys):
    late, track, unseen = tmp_path / "late.mcap", tmp_path / "track.mcap", tmp_path / "unseen.mcap"
    _write(late, Y_GRAZE, Y_GRAZE, tile_t=(0.40, 0.46))
    _write(track, traj_y=POLE[1] + POLE_R + 0.45, state_y=Y_GRAZE, tile_t=(0.1, 0.12))
    _write(unseen, Y_GRAZE, Y_GRAZE, tile_t=None)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file")
    out = tmp_path / "all.json"
    p = argparse.ArgumentParser()
    explain.add_arguments(p)
    args = p.parse_args([str(x) for x in (late, track, garbage, unseen)] + ["--json", str(out)])
    assert explain.run(args) == 2                      # the bad file is named, the others explained
    captured = capsys.readouterr()
    assert "cannot read" in captured.err and "garbage.mcap" in captured.err
    text = captured.out
    assert text.count("== ") == 3 and f"== {track}" in text
    assert "3 collision(s) in 3 of 3 session(s)" in text
    rows = {line.split()[0] + " " + line.split()[1]: line.split()[2:] for line in text.splitlines()
            if line.startswith("hit ")}
    # tracking, seen in time, seen late, unseen; guided clear / into (no guidance in these)
    assert rows["hit obstacle0"] == ["1", "1", "0", "1", "0", "0"]
    saved = json.loads(out.read_text())
    assert [r["session"] for r in saved] == [str(late), str(track), str(unseen)]
    assert [len(r["collisions"]) for r in saved] == [1, 1, 1]
    assert saved[1]["collisions"][0]["verdict"].startswith("tracking")


def test_the_guidance_before_a_collision_is_judged_by_the_straight_line_to_its_point(tmp_path, capsys):
    """At t = 0.3 s the vehicle is at x = 13.7 on its line 0.15 m from the pole.  A point beside
    the pole (y = 6.43) is reached in a straight line 0.59 m clear of it: the person led clear and
    the plan did not follow; a point behind the pole's centre is reached only through it.  The
    verdict judges the point the last ok guidance replan took, not a later click refused."""
    beside, behind = np.array([18.5, 6.43, 1.5]), np.array([18.5, 5.33, 1.5])
    start = _line(Y_GRAZE)(0.3)[:2]
    paths = {}
    for name, point in (("beside", beside), ("behind", behind)):
        paths[name] = tmp_path / f"{name}.mcap"
        refused = behind if name == "beside" else beside          # a later click the planner could not use
        _write(paths[name], Y_GRAZE, Y_GRAZE, tile_t=(0.85, 0.90),
               guidance=[(0.1, (15.0, 9.0, 1.5)), (0.3, point), (0.6, refused)],
               replans=[(0.1, "guidance", "ok", (15.0, 9.0, 1.5)), (0.3, "guidance", "ok", point),
                        (0.6, "guidance", "infeasible", refused)])

    def line_clearance(point):   # from the pole's axis to the straight line, less its radius
        d, v = point[:2] - start, POLE - start
        return abs(d[0] * v[1] - d[1] * v[0]) / np.linalg.norm(d) - POLE_R

    [c] = explain.explain_session(paths["beside"])
    assert [g.t for g in c.guidance] == [0.1, 0.3, 0.6]                     # every point given
    assert c.guidance[2].clearance_line < 0                                  # the refused one: through
    g = c.guidance_followed
    assert g.t == pytest.approx(0.3) and g.point == pytest.approx(beside.tolist())
    assert g.clearance_line == pytest.approx(line_clearance(beside), abs=0.02) and g.clearance_line > c.radius
    assert g.clearance_point == pytest.approx(1.5, abs=1e-3)        # the floor, 1.5 m below
    assert c.guidance[1] == g                                        # the replan took it at its click
    assert explain.guidance_kind(c) == "clear"
    assert c.verdict.startswith("seen late") and "the guidance last followed (replan at t=0.30 s) led clear" in c.verdict
    text = explain.report([c])
    assert text.count(" given ") == 3 and "last followed" in text

    [c] = explain.explain_session(paths["behind"])
    through = c.guidance_followed.clearance_line
    assert through == pytest.approx(line_clearance(behind), abs=0.02) and through < 0   # inside the pole
    assert explain.guidance_kind(c) == "into" and "led into a surface" in c.verdict
    assert explain.verdict_kind(c) == "seen late"

    p = argparse.ArgumentParser()
    explain.add_arguments(p)
    assert explain.run(p.parse_args([str(paths["beside"]), str(paths["behind"])])) == 0
    rows = {line.split()[1]: line.split()[2:] for line in capsys.readouterr().out.splitlines()
            if line.startswith("hit ")}
    assert rows["obstacle0"] == ["0", "0", "2", "0", "1", "1"]


def test_undecodable_messages_are_skipped_with_a_warning(tmp_path, caplog):
    path = tmp_path / "late.mcap"
    _write(path, Y_GRAZE, Y_GRAZE, tile_t=(0.40, 0.46))
    bad = tmp_path / "bad.mcap"
    from common.recording import read_metadata, read_session

    with SessionWriter(bad, read_metadata(path)) as w:
        for k, rec in enumerate(read_session(path)):
            w.write(rec.key, rec.payload, rec.log_time_ns)
            if k == 3:   # garbage under a trajectory, a tile and a state key
                for key in ("htp/ex/planner/trajectory", "htp/ex/map/edf/1/2/3", "htp/ex/sim/state"):
                    w.write(key, b"\xc1 not msgpack", rec.log_time_ns)
    [good] = explain.explain_session(path)
    with caplog.at_level("WARNING"):
        [c] = explain.explain_session(bad)
    assert c.verdict == good.verdict and c.seen_depth_t == good.seen_depth_t
    assert "3 recorded messages could not be decoded" in caplog.text


def _miss_session(path, plan_offset: float, click_offset: float, brake: bool = False) -> float:
    """A flight at 4 m/s along gate 2's normal of short_course_changed (index 1), planned to cross
    its plane ``plan_offset`` m beside the centre, a click 0.5 s before whose ray meets the plane
    ``click_offset`` m beside it, [a brake and resume], and the referee's miss; returns its time."""
    from common.scenario import load_scenario

    gate = load_scenario("short_course_changed").gates[1]
    n, lat = np.asarray(gate.normal), np.asarray(gate.lateral)
    i = np.arange(20) - 2.5
    ctrl = gate.center + plan_offset * lat + np.outer(i - 8.0, n)           # 1 m per 0.25 s knot
    traj = UniformBSpline(0.0, 0.25, ctrl)
    ts = np.arange(0.0, 3.0, 0.01)
    t_cross = float(ts[np.argmin(np.abs(gate.to_gate_frame(traj(ts))[:, 0]))])
    start = traj(t_cross - 0.5)
    point = start + 0.5 * ((gate.center + click_offset * lat) - start)     # half way to the plane, on the ray

    def put(w, msg, t_rx):
        w.write(f"htp/ex/{msg.KEY}", m.encode(msg), WALL0 + int(round(t_rx * 1e9)))

    with SessionWriter(path, {"scenario": "short_course_changed"}) as w:
        put(w, m.TrajectoryMsg(t=0.0, seq=0, trajectory=traj, reason=m.TrajectoryReason.INITIAL), 0.0)
        items = [(t, m.State(t=t, p=traj(t), v=traj(t, 1), a=np.zeros(3), q=np.array([1.0, 0, 0, 0]), w=np.zeros(3),
                             seq=k)) for k, t in enumerate(ts)]
        items.append((t_cross - 0.5, m.Guidance(t=t_cross - 0.5, seq=0, p=point, click_seq=0)))
        if brake:
            items += [(t_cross - 0.9, m.PlannerLog(t=t_cross - 0.9, seq=0, reason="brake", status="infeasible")),
                      (t_cross - 0.4, m.PlannerLog(t=t_cross - 0.4, seq=1, reason="resume", status="ok"))]
        items.append((t_cross, m.Event(t=t_cross, kind=m.EventKind.GATE_MISSED, gate=1,
                                       detail=f"gate2 missed: crossed its plane outside the opening at "
                                              f"({plan_offset:+.2f}, +0.00) m from its centre")))
        for t_rx, msg in sorted(items, key=lambda x: x[0]):
            put(w, msg, t_rx)
    return t_cross


def test_a_missed_gate_is_explained_by_where_the_plan_and_the_click_crossed_its_plane(tmp_path, capsys):
    """Planned 1.5 m beside the centre (the opening's half-width is 0.8 m), after a brake and a
    click aimed 1.4 m beside: *planned outside*; planned through the centre: *tracking*."""
    outside = tmp_path / "outside.mcap"
    t_miss = _miss_session(outside, plan_offset=1.5, click_offset=1.4, brake=True)
    [c] = explain.explain_misses(outside)
    assert c.t == pytest.approx(t_miss) and c.gate == 1 and c.tracked_seq == 0
    assert c.planned.lateral == pytest.approx(1.5, abs=0.01) and not c.planned.inside
    [(t_click, _, aim)] = c.guidance
    assert t_click == pytest.approx(t_miss - 0.5) and aim.lateral == pytest.approx(1.4, abs=0.01) and not aim.inside
    assert explain.miss_kind(c) == "planned outside"
    assert "brake at t=" in c.verdict and "resume at t=" in c.verdict and "aimed outside the opening" in c.verdict

    inside = tmp_path / "inside.mcap"
    _miss_session(inside, plan_offset=0.0, click_offset=0.2)
    [c] = explain.explain_misses(inside)
    assert c.planned.inside and explain.miss_kind(c) == "tracking" and c.guidance[0][2].inside
    assert explain.explain_session(inside) == []              # a miss is not a collision

    p = argparse.ArgumentParser()
    explain.add_arguments(p)
    out = tmp_path / "all.json"
    assert explain.run(p.parse_args([str(outside), str(inside), "--json", str(out)])) == 0
    text = capsys.readouterr().out
    assert "missed gate 1 at t=" in text and "2 gate(s) missed in 2 of 2 session(s)" in text
    assert [line.split()[1:] for line in text.splitlines() if line.startswith("gate2 ")] == [["1", "1", "0"]]
    saved = json.loads(out.read_text())
    assert [len(r["misses"]) for r in saved] == [1, 1]
    with pytest.raises(ValueError, match="window"):
        explain.explain_misses(outside, window_s=0.0)
