"""The synthetic pilot: reproducible from its seed, aims through the next gate's opening,
around obstacles; the replay pilot re-issues recorded clicks at their times."""
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from common.camera import PinholeCamera
from services.operator.config import PilotConfig
from services.operator.pilot import ClickIntent, ReplayPilot, SyntheticPilot, gate_aim, load_clicks

H, W = 120, 160


@dataclass
class Frame:
    t: float
    seq: int
    object_ids: np.ndarray


def ring(ids, gate, top, left, size, bar):
    """Draw gate ``gate``'s square frame (outer ``size`` px, bars ``bar`` px) into ids."""
    ids[top:top + size, left:left + size] = 100 + gate
    ids[top + bar:top + size - bar, left + bar:left + size - bar] = 0
    return (top + bar, top + size - bar, left + bar, left + size - bar)   # opening rows/cols (half-open)


def inside(click, box, shape=(H, W)):
    r0, r1, c0, c1 = box
    x, y = click.u * shape[1], click.v * shape[0]
    return c0 <= x <= c1 and r0 <= y <= r1


def two_gate_frame():
    ids = np.ones((H, W), np.int32)
    ids[: H // 2] = 0                    # sky above the horizon
    box0 = ring(ids, 0, 30, 20, 40, 5)
    box1 = ring(ids, 1, 40, 100, 30, 4)
    return ids, box0, box1


def fly(pilot, ids, t_end=6.0, rate=15.0, start_seq=0, t0=0.0):
    clicks = []
    for k in range(int(t_end * rate)):
        clicks += pilot.observe(Frame(t0 + k / rate, start_seq + k, ids))
    return clicks + pilot.poll(1e9)


def test_same_seed_same_clicks_other_seed_other_clicks():
    ids, _, _ = two_gate_frame()
    a, b, c = (fly(SyntheticPilot(s), ids) for s in (7, 7, 8))
    assert a == b
    assert [(x.t, x.u, x.v) for x in a] != [(x.t, x.u, x.v) for x in c]


def test_clicks_inside_the_next_gates_opening_and_follows_gate_passes():
    ids, box0, box1 = two_gate_frame()
    pilot = SyntheticPilot(3, PilotConfig(pixel_noise_px=1.0))
    first = fly(pilot, ids, t_end=3.0)
    assert first and all(c.gate == 0 and inside(c, box0) for c in first)
    pilot.on_event({"kind": "gate_passed", "gate": 0})
    later = fly(pilot, ids, t_end=3.0, start_seq=100, t0=10.0)
    assert later and all(c.gate == 1 and inside(c, box1) for c in later)


def test_the_aim_is_the_openings_centre_not_the_bars():
    ids, box0, _ = two_gate_frame()
    aim = gate_aim(ids, 0)
    r0, r1, c0, c1 = box0
    assert aim.intent is ClickIntent.GATE
    assert aim.x == pytest.approx((c0 + c1 - 1) / 2, abs=1.0)
    assert aim.y == pytest.approx((r0 + r1 - 1) / 2, abs=1.0)


def test_timing_follows_reaction_delay_and_click_rate():
    ids, _, _ = two_gate_frame()
    cfg = PilotConfig()
    pilot = SyntheticPilot(11, cfg)
    seen = {}
    clicks = []
    for k in range(300):
        f = Frame(k / 30.0, k, ids)
        seen[k] = f.t
        clicks += pilot.observe(f)
    assert len(clicks) > 5
    for c in clicks:
        delay = c.t - seen[c.frame_seq]
        assert cfg.reaction_delay_s[0] <= delay <= cfg.reaction_delay_s[1]
    decided = np.array([seen[c.frame_seq] for c in clicks])
    gaps = np.diff(decided)
    assert np.all(gaps >= 1.0 / cfg.click_rate_hz[1] - 1e-9)
    assert np.all(gaps <= 1.0 / cfg.click_rate_hz[0] + 1.0 / 30 + 1e-9)
    assert [c.seq for c in clicks] == list(range(len(clicks)))


def test_an_obstacle_in_the_opening_is_clicked_around():
    ids, box0, _ = two_gate_frame()
    r0, r1, c0, c1 = box0
    ids[:, c0 + 4:c0 + 16] = 200        # a pole in front of the gate, left of the opening's centre
    cfg = PilotConfig()
    aim = gate_aim(ids, 0, cfg)
    assert aim.intent is ClickIntent.AVOID
    assert ids[int(aim.y), int(aim.x)] < 100
    # into the opening's free part beside the pole, keeping beside_gate_gap_frac of both gaps:
    # of obstacle_gap_widths x its width from the pole, of clearance_frac x the opening from the bar
    frac, want = cfg.beside_gate_gap_frac, cfg.clearance_frac * (c1 - c0)
    assert c0 + 16 + frac * cfg.obstacle_gap_widths * 12 - 1 <= aim.x <= c1 - frac * want and r0 <= aim.y < r1
    # without that rule the click goes beside the pole with the whole gap
    wide = gate_aim(ids, 0, PilotConfig(beside_gate_gap_frac=0.0))
    assert wide.intent is ClickIntent.AVOID and wide.x >= c0 + 15 + cfg.obstacle_gap_widths * 12 - 1
    # a far (thin) obstacle is no reason to leave the opening: the aim stays inside it
    ids2, box, _ = two_gate_frame()
    ids2[box[0]:box[1], box[2] + 2:box[2] + 4] = 200
    aim2 = gate_aim(ids2, 0, cfg)
    assert box[2] + 4 <= aim2.x < box[3] and box[0] <= aim2.y < box[1]


def test_a_hidden_gate_behind_a_near_obstacle_gives_a_click_beside_it():
    ids = np.ones((H, W), np.int32)
    ids[:, 60:100] = 200                # a big box fills the way ahead, the gate is behind it
    aim = gate_aim(ids, 0)
    assert aim is not None and aim.intent is ClickIntent.AVOID
    assert not (60 <= aim.x < 100)
    assert aim.x < 60 - 0.25 * 40 or aim.x >= 100 + 0.25 * 40


def test_nothing_in_view_means_no_click():
    ids = np.ones((H, W), np.int32)
    pilot = SyntheticPilot(0)
    assert fly(pilot, ids, t_end=2.0) == []


def test_finished_stops_clicking():
    ids, _, _ = two_gate_frame()
    pilot = SyntheticPilot(0, n_gates=2)
    pilot.on_event({"kind": "gate_passed", "gate": 1})
    assert pilot.finished and fly(pilot, ids, t_end=2.0) == []


def test_replay_reissues_recorded_clicks_at_their_times(tmp_path):
    recorded = [{"t": 0.5, "u": 0.2, "v": 0.4, "seq": 0}, {"t": 1.25, "u": 0.7, "v": 0.5, "seq": 1}]
    path = tmp_path / "session.json"
    path.write_text(json.dumps({"clicks": recorded}))
    pilot = ReplayPilot(path)
    ids = np.zeros((H, W), np.int32)
    got = []
    for k in range(40):
        for c in pilot.observe(Frame(k * 0.1, k, ids)):
            got.append((k, c))
    assert [c.seq for _, c in got] == [0, 1]
    assert [(c.u, c.v, c.t) for _, c in got] == [(0.2, 0.4, 0.5), (0.7, 0.5, 1.25)]
    for k, c in got:                     # issued on the first frame at or after its time, on that frame
        assert k * 0.1 >= c.t - 1e-9 > (k - 1) * 0.1 - 1e-9 and c.frame_seq == k and c.source == "replay"


def test_replay_casts_each_click_from_the_frame_it_was_decided_on():
    """A recorded click made at 0.9 s on frame 4 (0.4 s, the reaction delay before) is cast
    from the live frame 4, not from the frame current at 0.9 s; one recorded on a frame the
    live run has not shown yet, or with no frame, from the current frame."""
    recorded = [{"t": 0.9, "u": 0.2, "v": 0.4, "seq": 0, "frame_seq": 4},
                {"t": 1.5, "u": 0.7, "v": 0.5, "seq": 1, "frame_seq": 30},
                {"t": 2.0, "u": 0.5, "v": 0.5, "seq": 2}]
    pilot = ReplayPilot(recorded)
    ids = np.zeros((H, W), np.int32)
    got = {c.seq: (k, c.frame_seq) for k in range(40) for c in pilot.observe(Frame(k * 0.1, k, ids))}
    assert got == {0: (9, 4), 1: (15, 15), 2: (20, 20)}


def test_replay_reads_a_flight_reports_click_log_and_refuses_files_without_clicks(tmp_path):
    """A flight report counts its clicks in ``clicks`` and lists them in ``click_log`` (with the
    pilot's intent and the operator's status): the list is what is replayed.  A JSON map with no
    list of clicks is refused with a clear error, not a crash."""
    log = [{"t": 0.5, "u": 0.2, "v": 0.4, "seq": 0, "frame_seq": 5, "intent": "gate", "status": "ok"},
           {"t": 1.25, "u": 0.7, "v": 0.5, "seq": 1, "frame_seq": 12, "intent": "avoid", "status": "ok"}]
    report = tmp_path / "flight.json"
    report.write_text(json.dumps({"scenario": "short_course_changed", "clicks": 2, "click_log": log}))
    assert load_clicks(report) == log
    assert len(ReplayPilot(report)) == 2
    for bad in ({"clicks": 2}, {"scenario": "x"}, {"click_log": "none"}):
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="no list of clicks"):
            ReplayPilot(path)


def test_replay_rejects_bad_records():
    with pytest.raises(ValueError):
        ReplayPilot([{"t": 0.1, "u": 1.5, "v": 0.5}])
    with pytest.raises(ValueError):
        ReplayPilot([{"u": 0.5, "v": 0.5}])
    for bad in (-1, 2.5, "3", True):
        with pytest.raises(ValueError, match="frame_seq"):
            ReplayPilot([{"t": 0.1, "u": 0.5, "v": 0.5, "frame_seq": bad}])


def test_clicks_pending_for_a_passed_gate_are_withdrawn():
    ids, _, _ = two_gate_frame()
    pilot = SyntheticPilot(2)
    assert pilot.observe(Frame(0.0, 0, ids)) == []      # decided, due a reaction delay later
    assert pilot.next_due() is not None
    pilot.on_event({"kind": "gate_passed", "gate": 0})
    assert pilot.next_due() is None and pilot.poll(10.0) == []


def test_a_gate_cut_by_the_top_border_is_aimed_above_its_visible_part():
    ids = np.ones((H, W), np.int32)
    ids[:40] = 0
    # a 40 px square gate whose top 20 rows lie above the image: only its lower half shows
    full = np.zeros((H + 20, W), np.int32)
    ring(full, 0, 0, 60, 40, 5)
    ids[full[20:] == 100] = 100
    aim = gate_aim(ids, 0)
    assert aim.intent is ClickIntent.GATE
    assert aim.x == pytest.approx(79.5, abs=1.0)
    assert aim.y == pytest.approx(0.0, abs=1.0)     # the true centre (row -0.5) clipped to the image


def test_beside_a_rolled_pole_means_across_its_axis():
    yy, xx = np.mgrid[0:H, 0:W]
    ids = np.ones((H, W), np.int32)
    # a pole tilted by 20 degrees (camera roll), 16 px thick, through the image centre
    tilt = np.radians(20.0)
    d = (xx - W / 2) * np.cos(tilt) - (yy - H / 2) * np.sin(tilt)
    ids[np.abs(d) <= 8] = 200
    aim = gate_aim(ids, 0)                      # gate hidden behind it: go beside
    assert aim is not None and aim.intent is ClickIntent.AVOID
    offset = np.array([aim.x - W / 2, aim.y - H / 2])
    across = np.array([np.cos(tilt), -np.sin(tilt)])
    assert abs(offset @ across) >= 8 + PilotConfig().obstacle_gap_widths * 16 - 2   # past the edge by the gap
    assert ids[int(aim.y), int(aim.x)] == 1


def test_a_chosen_side_around_an_obstacle_is_kept():
    ids = np.ones((H, W), np.int32)
    ids[:, 70:86] = 200                 # a pole ahead, the gate hidden behind it
    first = gate_aim(ids, 0)
    for side in (-1, 1):
        aim = gate_aim(ids, 0, avoid_side=side)
        assert aim.side == side and (aim.x < 70 if side < 0 else aim.x >= 86)
    assert first.side in (-1, 1)


def test_replay_reads_recorded_mcap_sessions():
    from pathlib import Path

    sessions = sorted((Path(__file__).resolve().parents[2] / "data").glob("*.mcap"))
    assert sessions, "tests/data holds recorded sessions"
    for path in sessions:
        pilot = ReplayPilot(path)
        n = len(pilot)
        assert n > 0
        got = pilot.poll(1e9)
        assert len(got) == n and all(c.source == "replay" for c in got)
        assert [c.t for c in got] == sorted(c.t for c in got)


# ------------------------------------------------------------------ clearance of beside-clicks
def _pole_frame(col0=70, width=16):
    ids = np.ones((H, W), np.int32)
    ids[:, col0:col0 + width] = 200          # a pole ahead, the gate hidden behind it
    return ids


def test_a_wider_gap_puts_the_beside_click_further_from_the_obstacle():
    ids = _pole_frame()
    near = gate_aim(ids, 0)
    far = gate_aim(ids, 0, min_gap_px=30.0)
    assert near is not None and far is not None and near.intent is far.intent is ClickIntent.AVOID
    edge = lambda a: min(abs(a.x - 70), abs(a.x - 85))   # noqa: E731  distance to the pole edge, px
    assert edge(far) > edge(near) and edge(far) >= 30.0 - 1.0


def test_the_pilot_keeps_a_metric_clearance_at_the_expected_guidance_depth():
    """min gap = fx x clearance / depth: a slower drone (nearer guidance point) needs a wider angle."""
    cfg = PilotConfig(obstacle_clearance_m=1.0, expected_t_pred_s=1.0, expected_min_depth_m=2.5)
    slow, fast = SyntheticPilot(0, cfg), SyntheticPilot(0, cfg)
    slow.speed, fast.speed = 2.0, 8.0
    frame = Frame(0.0, 0, _pole_frame())
    fx = W / 2.0                                  # 90 deg field of view without a camera model
    assert slow.min_gap_px(frame) == pytest.approx(fx * 1.0 / 2.5)   # floored at min depth
    assert fast.min_gap_px(frame) == pytest.approx(fx * 1.0 / 8.0)


def test_an_obstacle_being_passed_gets_no_beside_click():
    ids = _pole_frame(col0=60, width=40)         # very near: 40 px thick
    assert gate_aim(ids, 0) is not None
    assert gate_aim(ids, 0, max_thickness_px=30.0) is None


def test_attention_moves_to_the_next_gate_when_the_current_one_fills_the_view():
    ids = np.ones((H, W), np.int32)
    ring(ids, 0, 0, 10, 110, 8)                  # gate 0 spans 110 of 160 px: about to be passed
    pilot = SyntheticPilot(0, PilotConfig(look_ahead_gate_frac=0.6), n_gates=3)
    pilot.observe(Frame(0.0, 0, ids))
    assert pilot.next_gate == 1
    last = SyntheticPilot(0, PilotConfig(look_ahead_gate_frac=0.6), n_gates=1)
    last.observe(Frame(0.0, 0, ids))
    assert last.next_gate == 0                   # the last gate is never skipped


def test_attention_moves_on_from_a_gate_judged_nearer_than_speed_x_gate_passing_s():
    """Distance judged as fx x gate size / apparent span: a gate spanning 40 px of a 90 deg,
    160 px view is fx 80 x 2 m / 40 px = 4 m away -- being passed at 10 m/s with 0.5 s
    (5 m), not at 6 m/s (3 m); off by default; the last gate is kept."""
    ids = np.ones((H, W), np.int32)
    ring(ids, 0, 40, 100, 40, 5)                 # oblique / at the edge: well under 60 % of the width
    cfg = PilotConfig(gate_passing_s=0.5, typical_gate_size_m=2.0)
    for speed, moved_on in ((10.0, True), (6.0, False)):
        pilot = SyntheticPilot(0, cfg, n_gates=3)
        pilot.speed = speed
        pilot.observe(Frame(0.0, 0, ids))
        assert pilot.next_gate == (1 if moved_on else 0)
    off = SyntheticPilot(0, PilotConfig(gate_passing_s=0.0), n_gates=3)
    off.speed = 10.0
    off.observe(Frame(0.0, 0, ids))
    assert off.next_gate == 0
    last = SyntheticPilot(0, cfg, n_gates=1)
    last.speed = 10.0
    last.observe(Frame(0.0, 0, ids))
    assert last.next_gate == 0


@dataclass
class CameraFrame:
    t: float
    seq: int
    object_ids: np.ndarray
    camera: object


def _gate_seen(camera, distance, bearing_deg, size=2.0):
    """Object ids (H, W) of a camera seeing gate 0 (outer ``size`` m, square, facing the
    camera) ``distance`` m away, ``bearing_deg`` to the right of the optical axis, level."""
    b = math.radians(bearing_deg)
    centre = distance * np.array([math.sin(b), 0.0, math.cos(b)])        # camera frame: x right, y down, z ahead
    across = np.array([math.cos(b), 0.0, -math.sin(b)])                  # the square's horizontal edge direction
    s = np.linspace(-0.5, 0.5, 401) * size
    pts = (centre[None, None, :] + s[:, None, None] * across[None, None, :]
           + s[None, :, None] * np.array([0.0, 1.0, 0.0])[None, None, :]).reshape(-1, 3)
    u = camera.fx * pts[:, 0] / pts[:, 2] + camera.cx
    v = camera.fy * pts[:, 1] / pts[:, 2] + camera.cy
    ids = np.zeros((camera.height, camera.width), np.int32)
    inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    ids[v[inside].astype(int), u[inside].astype(int)] = 100          # a trapezoid seen off-axis
    return ids


def test_a_gate_off_the_optical_axis_is_judged_as_far_as_one_on_it():
    """A pinhole view stretches what lies off its axis: a gate 4 m away 40 deg to the side
    spans 1/cos(40 deg) = 1.3 x the pixels (rows) it does straight ahead.  Its angular extent (the angle between the
    camera rays through its edges) is the same, and so is the distance the pilot judges:
    at 6 m/s with gate_passing_s 0.5 s (3 m) neither is being passed; 2.5 m away both are."""
    from services.operator.pilot import angular_extent

    cam = PinholeCamera.from_fov(640, 480, math.radians(90.0))
    ahead, side = _gate_seen(cam, 4.0, 0.0), _gate_seen(cam, 4.0, 40.0)
    span = [max(np.ptp(np.flatnonzero(ids.any(axis=a))) + 1 for a in (0, 1)) for ids in (ahead, side)]
    assert span[1] > 1.25 * span[0]                                       # the pixels disagree ...
    true = 2.0 * math.atan(1.0 / 4.0)
    for ids in (ahead, side):                                             # ... the angles do not
        assert angular_extent(ids == 100, cam.K) == pytest.approx(true, rel=0.05)
    cfg = PilotConfig(gate_passing_s=0.5, typical_gate_size_m=2.0)
    for distance, passed in ((4.0, False), (2.5, True)):
        for bearing in (0.0, 40.0):
            pilot = SyntheticPilot(0, cfg, n_gates=3)
            pilot.speed = 6.0
            pilot.observe(CameraFrame(0.0, 0, _gate_seen(cam, distance, bearing), cam))
            assert pilot.next_gate == (1 if passed else 0), (distance, bearing)


def test_no_beside_click_for_an_obstacle_passed_before_the_click_lands():
    """A pole 18 px thick in a 160 px, 90 deg view is judged fx 80 x 0.6 m / 18 px = 2.7 m
    away: at 4.5 m/s the drone is there in 0.6 s, about when a click decided now lands
    (reaction 0.3-0.6 s).  With the default obstacle_passing_s the pilot no longer clicks
    beside it; with 0.5 s (2.25 m) it still did."""
    ids = _pole_frame(col0=70, width=18)
    clicks = {}
    for name, cfg in (("default", PilotConfig()), ("0.5 s", PilotConfig(obstacle_passing_s=0.5))):
        pilot = SyntheticPilot(0, cfg)
        pilot.speed = 4.5
        clicks[name] = fly(pilot, ids, t_end=2.0)   # frames without a pose: the speed stays
    assert clicks["default"] == []
    assert clicks["0.5 s"] and all(c.intent is ClickIntent.AVOID for c in clicks["0.5 s"])


# ------------------------------------------------------------------ sizes are angles, not pixels
def test_a_wider_view_does_not_make_an_obstacle_look_farther():
    """A pole 10 px thick ahead, the gate hidden: in a 160 px wide 90 deg view (fx = 80 px)
    it is not thick enough to block the way (0.08 x 160 = 12.8 px), so no click; in a
    120 deg view (fx = 46 px) the same 10 px fill a wider angle than 12.8 px at 90 deg, so
    it blocks the way and gets a click beside it: nearness is judged from the angle."""
    ids = _pole_frame(col0=75, width=10)
    wide_fx = (W / 2) / math.tan(math.radians(60.0))
    assert gate_aim(ids, 0) is None
    assert gate_aim(ids, 0, fx=W / 2) is None          # fx of a 90 deg view: the same as none
    wide = gate_aim(ids, 0, fx=wide_fx)
    assert wide is not None and wide.intent is ClickIntent.AVOID
    assert wide.x < 75 or wide.x >= 85


def test_the_focal_length_is_read_from_the_frame_as_either_deployment_sends_it():
    """Lockstep hands the pilot the sim's frames (``camera.K``); the process deployment
    sends ``K`` (services/operator/node.py, pilot_view).  Both give the same fx."""
    from types import SimpleNamespace

    cam = PinholeCamera.from_fov(W, H, math.radians(120.0))
    ids = np.zeros((H, W), np.int32)
    sim_frame = SimpleNamespace(camera=cam, object_ids=ids)
    process_frame = SimpleNamespace(K=cam.K, object_ids=ids)
    bare = SimpleNamespace(object_ids=ids)
    assert SyntheticPilot._fx(sim_frame) == SyntheticPilot._fx(process_frame) == pytest.approx(cam.K[0])
    assert cam.K[0] < W / 2 - 30
    assert SyntheticPilot._fx(bare) == pytest.approx(W / 2)
