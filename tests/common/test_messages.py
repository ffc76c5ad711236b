"""Wire messages: round trips, validation, and that garbage only ever raises DecodeError."""
from __future__ import annotations

import math
import random

import msgpack
import numpy as np
import pytest

from common import messages as m
from common.bspline import UniformBSpline
from common.messages import DecodeError, ErrorCode


def _spline(n=12, seed=0) -> UniformBSpline:
    rng = np.random.default_rng(seed)
    return UniformBSpline(t0=1.5, dt=0.4, ctrl=rng.uniform(1, 4, size=(n, 3)), degree=5)


def _quat(rng) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def examples(seed=0) -> list[m.Message]:
    """One valid instance of every message type."""
    rng = np.random.default_rng(seed)
    pose = m.PoseMsg(rng.uniform(0, 5, 3), np.array(_quat(rng)))
    ids = rng.integers(0, 300, size=(6, 8)).astype(np.uint16)
    return [
        m.State(t=1.25, p=rng.uniform(0, 5, 3), v=rng.normal(size=3), a=rng.normal(size=3), q=np.array(_quat(rng)),
                w=rng.normal(size=3), seq=7, stamp_ns=123),
        m.DepthCloud(t=2.0, seq=3, pose=pose, points=rng.uniform(0, 5, (50, 3)).astype(np.float32), range_max=2.5,
                     camera=(320, 240, 160.0, 160.0, 160.0, 120.0), stamp_ns=5),
        m.FpvFrame(t=2.0, seq=4, width=8, height=6, K=(10.0, 10.0, 4.0, 3.0), pose=pose, format="rgb8",
                   image=rng.integers(0, 255, 8 * 6 * 3).astype(np.uint8).tobytes(), object_ids=ids, stamp_ns=9),
        m.Event(t=3.0, kind=m.EventKind.GATE_PASSED, gate=2, detail="through the middle", seq=1, stamp_ns=11),
        m.EdfTile(t=3.5, index=(1, -2, 0), version=4, resolution=0.05, tile_size=4, origin=(0.0, 0.0, 0.0), d_max=1.0,
                  codes=rng.integers(0, 65535, (4, 4, 4)).astype(np.uint16), seq=2, depth_seq=3, depth_stamp_ns=77,
                  stamp_ns=13),
        m.Click(t=4.0, seq=1, u=0.25, v=0.75, source=m.ClickSource.SYNTHETIC, frame_seq=4, stamp_ns=15),
        m.Guidance(t=4.0, seq=1, p=np.array([3.0, 2.0, 1.5]), click_seq=1, stamp_ns=17),
        m.ReplanRequest(seq=5, mode=m.ReplanMode.HTP, guidance=np.array([3.0, 2.0, 1.5]), t=4.1, click_seq=1,
                        click_stamp_ns=15, stamp_ns=19, guidance_origin=np.array([0.5, 1.0, 1.4])),
        m.ReplanReply(seq=5, status=m.ReplanStatus.OK, trajectory=_spline(), segment=(3, 8), iterations=22,
                      evaluations=40, opt_ms=12.5, costs={k: 1.0 for k in m.COST_KEYS}, request_stamp_ns=19, t=4.1,
                      t_start=4.3, stamp_ns=21),
        m.TrajectoryMsg(t=4.1, seq=2, trajectory=_spline(), reason=m.TrajectoryReason.GUIDANCE, replan_seq=5,
                        trigger_stamp_ns=19, stamp_ns=23),
        m.Metrics(t=5.0, seq=3, service="mapper", latency_ms={"depth_to_tile": [1.5, 2.5]}, counters={"tiles": 4},
                  applied=((2, 4.2),), stamp_ns=25),
        m.PlannerLog(t=4.1, seq=2, reason="guidance", status="ok", request_seq=5, trajectory_seq=2, opt_ms=12.5,
                     iterations=22, evaluations=40, segment=(3, 8), costs={"total": 2.0}, guidance=np.array([1.0, 2, 3]),
                     message="no collision-free span; no brake: hopeless", stamp_ns=27, hg_point=np.array([1.0, 2.2, 3])),
        m.Command(t=0.0, seq=3, name=m.CommandName.PAUSE, stamp_ns=29),
    ]


def _same(a, b) -> bool:
    """Deep equality of message fields (arrays, splines, nested poses)."""
    if isinstance(a, UniformBSpline):
        return (isinstance(b, UniformBSpline) and a.t0 == b.t0 and a.dt == b.dt and a.degree == b.degree
                and np.array_equal(a.ctrl, b.ctrl))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_round_trip_is_exact(msg):
    back = m.decode(type(msg), m.encode(msg))
    assert _same(msg, back)


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_unknown_keys_are_ignored(msg):
    wire = msg.to_wire()
    wire["from_the_future"] = {"anything": [1, 2, 3]}
    back = m.decode(type(msg), msgpack.packb(wire, use_bin_type=True))
    assert _same(msg, back)


def test_encode_stamps_wall_clock_when_unstamped():
    import time

    msg = m.Click(t=0.0, seq=0, u=0.5, v=0.5, source="console")
    before = time.time_ns()
    back = m.decode(m.Click, m.encode(msg))
    assert before <= back.stamp_ns <= time.time_ns()
    assert m.decode(m.Click, m.encode(msg, stamp_ns=42)).stamp_ns == 42


def test_arrays_are_little_endian_dtype_shape_data():
    a = np.arange(6, dtype=">f4").reshape(2, 3)
    w = m.array_to_wire(a)
    assert w["dtype"] == "<f4" and w["shape"] == [2, 3] and len(w["data"]) == 24
    assert np.array_equal(m.array_from_wire(w, "x"), a)
    # A plain list is accepted where the contract allows vectors as lists, and an array map too.
    d = examples()[0].to_wire()
    d["v"] = m.array_to_wire(np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(m.decode(m.State, m.encode_map(d)).v, [1, 2, 3])


def test_trajectory_decodes_to_a_spline_that_evaluates_like_the_original():
    s = _spline()
    back = m.decode(m.TrajectoryMsg, m.encode(m.TrajectoryMsg(t=0.0, seq=0, trajectory=s))).trajectory
    ts = np.linspace(s.t0, s.t_end, 17)
    for nu in range(4):
        assert np.allclose(s(ts, nu), back(ts, nu))


def test_a_trajectory_carries_its_switch_time_only_when_it_has_one():
    s = _spline()
    plain = m.TrajectoryMsg(t=1.0, seq=3, trajectory=s)
    assert "t_apply" not in plain.to_wire()
    assert m.decode(m.TrajectoryMsg, m.encode(plain)).t_apply is None
    timed = m.decode(m.TrajectoryMsg, m.encode(m.TrajectoryMsg(t=1.0, seq=4, trajectory=s, t_apply=1.25)))
    assert timed.t_apply == 1.25


# -- rejections --------------------------------------------------------------------------

def _reject(cls, wire_or_bytes, code: ErrorCode, limits=m.DEFAULT_LIMITS) -> DecodeError:
    data = wire_or_bytes if isinstance(wire_or_bytes, bytes) else msgpack.packb(wire_or_bytes, use_bin_type=True)
    with pytest.raises(DecodeError) as exc:
        m.decode(cls, data, limits)
    assert exc.value.code == code, exc.value
    assert exc.value.message
    return exc.value


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", b"\xa3abc", b"\x81\xa1t", b"\xdc\xff\xff"])
def test_malformed_msgpack(payload):
    _reject(m.State, payload, ErrorCode.MALFORMED)


REQUIRED = {
    m.State: ["t", "stamp_ns", "p", "v", "a", "q", "w"],
    m.DepthCloud: ["t", "stamp_ns", "seq", "pose", "points", "range_max"],
    m.FpvFrame: ["t", "stamp_ns", "seq", "width", "height", "K", "pose", "format", "image"],
    m.Event: ["t", "stamp_ns", "kind"],
    m.EdfTile: ["t", "stamp_ns", "index", "version", "resolution", "tile_size", "d_max", "distances"],
    m.Click: ["t", "stamp_ns", "seq", "u", "v", "source"],
    m.Guidance: ["t", "stamp_ns", "seq", "p", "click_seq"],
    m.ReplanRequest: ["seq", "stamp_ns", "mode"],
    m.ReplanReply: ["seq", "stamp_ns", "status"],
    m.TrajectoryMsg: ["t", "stamp_ns", "seq", "trajectory"],
    m.Metrics: ["t", "stamp_ns", "seq", "service"],
    m.PlannerLog: ["t", "stamp_ns", "seq", "reason", "status"],
    m.Command: ["t", "stamp_ns", "seq", "name"],
}


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_every_required_key_is_required(msg):
    for key in REQUIRED[type(msg)]:
        wire = msg.to_wire()
        del wire[key]
        err = _reject(type(msg), wire, ErrorCode.MISSING_KEY)
        assert repr(key) in err.message


def test_replan_request_optional_fields_may_be_absent():
    req = m.decode(m.ReplanRequest, m.encode_map({"seq": 1, "stamp_ns": 2, "mode": "non_hg"}))
    assert req.guidance is None and req.t is None and req.mode is m.ReplanMode.NON_HG


@pytest.mark.parametrize("key,value,code", [
    ("seq", "one", ErrorCode.WRONG_TYPE),
    ("seq", 1.0, ErrorCode.WRONG_TYPE),
    ("seq", True, ErrorCode.WRONG_TYPE),
    ("seq", -1, ErrorCode.OUT_OF_RANGE),
    ("stamp_ns", None, ErrorCode.WRONG_TYPE),
    ("mode", "fast", ErrorCode.OUT_OF_RANGE),
    ("mode", 3, ErrorCode.WRONG_TYPE),
    ("guidance", [1.0, 2.0], ErrorCode.WRONG_TYPE),
    ("guidance", [1.0, "x", 2.0], ErrorCode.WRONG_TYPE),
    ("guidance", [1.0, math.nan, 2.0], ErrorCode.NOT_FINITE),
    ("guidance", [1.0, math.inf, 2.0], ErrorCode.NOT_FINITE),
    ("guidance", [100.0, 2.0, 1.0], ErrorCode.OUT_OF_RANGE),
    ("guidance", [5.0, 2.0, -3.0], ErrorCode.OUT_OF_RANGE),
    ("t", -1.0, ErrorCode.OUT_OF_RANGE),
    ("t", math.nan, ErrorCode.NOT_FINITE),
    ("t", "now", ErrorCode.WRONG_TYPE),
    ("guidance_origin", [1.0, 2.0], ErrorCode.WRONG_TYPE),
    ("guidance_origin", [1.0, math.nan, 2.0], ErrorCode.NOT_FINITE),
    ("guidance_origin", [-50.0, 2.0, 1.0], ErrorCode.OUT_OF_RANGE),
])
def test_replan_request_rejections(key, value, code):
    wire = {"seq": 1, "stamp_ns": 2, "mode": "htp", "guidance": [5.0, 5.0, 1.0], "t": 1.0}
    wire[key] = value
    _reject(m.ReplanRequest, wire, code, m.Limits.for_world([20.0, 10.0, 5.0]))


def test_a_guidance_origin_needs_a_guidance_point():
    wire = {"seq": 1, "stamp_ns": 2, "mode": "htp", "guidance": None, "guidance_origin": [1.0, 1.0, 1.0]}
    err = _reject(m.ReplanRequest, wire, ErrorCode.MISSING_KEY, m.Limits.for_world([20.0, 10.0, 5.0]))
    assert "guidance_origin" in str(err)
    plain = m.decode(m.ReplanRequest, m.encode_map({"seq": 1, "stamp_ns": 2, "mode": "htp", "guidance": [1, 1, 1]}))
    assert plain.guidance_origin is None and "guidance_origin" not in plain.to_wire()


def test_guidance_inside_the_world_margin_is_accepted():
    lim = m.Limits.for_world([20.0, 10.0, 5.0], margin=1.0)
    req = m.decode(m.ReplanRequest, m.encode_map({"seq": 1, "stamp_ns": 2, "mode": "htp",
                                                  "guidance": [20.5, -0.5, 5.9]}), lim)
    assert np.allclose(req.guidance, [20.5, -0.5, 5.9])


def test_nan_inside_an_array_is_rejected():
    d = examples()[1].to_wire()
    pts = np.zeros((4, 3), dtype="<f4")
    pts[2, 1] = np.nan
    d["points"] = m.array_to_wire(pts)
    _reject(m.DepthCloud, d, ErrorCode.NOT_FINITE)


@pytest.mark.parametrize("mutate,code", [
    (lambda a: a.update(dtype=">f4"), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(dtype="<c8"), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(dtype="<f8"), ErrorCode.BAD_ARRAY),   # points must be float32
    (lambda a: a.update(shape=[4, 2]), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(shape=[4]), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(shape=[5, 3]), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(shape="4x3"), ErrorCode.BAD_ARRAY),
    (lambda a: a.update(data="text"), ErrorCode.WRONG_TYPE),
    (lambda a: a.update(data=a["data"][:-1]), ErrorCode.BAD_ARRAY),
    (lambda a: a.pop("shape"), ErrorCode.MISSING_KEY),
])
def test_inconsistent_array_maps(mutate, code):
    d = examples()[1].to_wire()
    d["points"] = m.array_to_wire(np.zeros((4, 3), dtype="<f4"))
    mutate(d["points"])
    _reject(m.DepthCloud, d, code)


def test_oversize_payloads_and_arrays():
    small = m.Limits(max_points=10)
    d = examples()[1].to_wire()
    d["points"] = m.array_to_wire(np.zeros((11, 3), dtype="<f4"))
    _reject(m.DepthCloud, d, ErrorCode.OVERSIZE, small)
    # A state message is small; a huge one is refused before it is parsed.
    _reject(m.State, msgpack.packb({"pad": b"x" * 10_000}), ErrorCode.OVERSIZE)
    _reject(m.State, b"\x00" * (m.DEFAULT_LIMITS.max_payload_bytes + 1), ErrorCode.OVERSIZE)


@pytest.mark.parametrize("field,value,code", [
    ("q", [1.0, 1.0, 0.0, 0.0], ErrorCode.OUT_OF_RANGE),
    ("q", [1.0, 0.0, 0.0], ErrorCode.WRONG_TYPE),
    ("p", [1e9, 0.0, 0.0], ErrorCode.OUT_OF_RANGE),
    ("t", 1e12, ErrorCode.OUT_OF_RANGE),
    ("v", {"x": 1}, ErrorCode.MISSING_KEY),
])
def test_state_rejections(field, value, code):
    d = examples()[0].to_wire()
    d[field] = value
    _reject(m.State, d, code)


def test_click_and_event_ranges():
    c = examples()[5].to_wire()
    for u in (-0.01, 1.01):
        _reject(m.Click, {**c, "u": u}, ErrorCode.OUT_OF_RANGE)
    _reject(m.Click, {**c, "source": "telepathy"}, ErrorCode.OUT_OF_RANGE)
    e = examples()[3].to_wire()
    _reject(m.Event, {**e, "kind": "explosion"}, ErrorCode.OUT_OF_RANGE)
    assert m.decode(m.Event, m.encode_map({**e, "gate": None})).gate is None


def test_trajectory_rejections():
    t = examples()[9].to_wire()
    few = m.trajectory_to_wire(_spline())
    few["ctrl"] = m.array_to_wire(np.zeros((5, 3)))
    _reject(m.TrajectoryMsg, {**t, "trajectory": few}, ErrorCode.OUT_OF_RANGE)
    for key, val, code in [("dt", 0.0, ErrorCode.OUT_OF_RANGE), ("dt", -1.0, ErrorCode.OUT_OF_RANGE),
                           ("degree", 9, ErrorCode.OUT_OF_RANGE), ("t0", math.inf, ErrorCode.NOT_FINITE)]:
        bad = m.trajectory_to_wire(_spline())
        bad[key] = val
        _reject(m.TrajectoryMsg, {**t, "trajectory": bad}, code)


def test_a_bad_switch_time_is_rejected():
    t = examples()[9].to_wire()
    _reject(m.TrajectoryMsg, {**t, "t_apply": math.nan}, ErrorCode.NOT_FINITE)
    _reject(m.TrajectoryMsg, {**t, "t_apply": -1.0}, ErrorCode.OUT_OF_RANGE)
    _reject(m.TrajectoryMsg, {**t, "t_apply": "soon"}, ErrorCode.WRONG_TYPE)


def test_fpv_and_tile_shape_checks():
    f = examples()[2].to_wire()
    _reject(m.FpvFrame, {**f, "image": f["image"][:-3]}, ErrorCode.BAD_ARRAY)
    _reject(m.FpvFrame, {**f, "format": "bmp"}, ErrorCode.OUT_OF_RANGE)
    _reject(m.FpvFrame, {**f, "object_ids": m.array_to_wire(np.zeros((8, 6), np.uint16))}, ErrorCode.BAD_ARRAY)
    _reject(m.FpvFrame, {**f, "K": [0.0, 10.0, 4.0, 3.0]}, ErrorCode.OUT_OF_RANGE)
    tile = examples()[4].to_wire()
    _reject(m.EdfTile, {**tile, "tile_size": 5}, ErrorCode.BAD_ARRAY)
    _reject(m.EdfTile, {**tile, "index": [1, 2]}, ErrorCode.WRONG_TYPE)


def test_edf_tile_matches_the_mapper_wire_format():
    from common.edf import TileLayout, TileUpdate, decode_tile

    layout = TileLayout(resolution=0.05, tile_size=8, origin=(0.0, 0.0, 0.0))
    dist = np.random.default_rng(1).uniform(0, 1.0, (8, 8, 8)).astype(np.float32)
    msg = m.EdfTile.of(TileUpdate((2, 3, 0), 5, dist), layout, d_max=1.0, t=1.0, depth_seq=9)
    back = m.decode(m.EdfTile, m.encode(msg))
    decoded = decode_tile(back.to_edf_wire())
    assert decoded.index == (2, 3, 0) and decoded.version == 5
    assert np.allclose(decoded.distances, dist, atol=1e-4)
    assert np.allclose(back.distances(), dist, atol=1e-4)
    assert back.key_suffix == "map/edf/2/3/0" and m.type_for_key(back.key_suffix) is m.EdfTile


def test_error_reply_payload():
    err = _reject(m.ReplanRequest, {"seq": 1}, ErrorCode.MISSING_KEY)
    reply = msgpack.unpackb(m.encode_map(err.to_reply()))
    assert reply["error"] == "missing_key" and "stamp_ns" in reply["message"]


def test_command_names_and_rejections():
    for name in ("start", "pause"):
        wire = m.Command(t=1.0, seq=0, name=m.CommandName(name)).to_wire()
        wire["stamp_ns"] = 1
        assert m.decode(m.Command, msgpack.packb(wire)).name is m.CommandName(name)
    wire = m.Command(t=1.0, seq=0, name=m.CommandName.START, stamp_ns=1).to_wire()
    err = _reject(m.Command, {**wire, "name": "launch"}, ErrorCode.OUT_OF_RANGE)
    assert "command.name" in err.message
    _reject(m.Command, {**wire, "name": 1}, ErrorCode.WRONG_TYPE)
    _reject(m.Command, {**wire, "seq": -1}, ErrorCode.OUT_OF_RANGE)
    _reject(m.Command, {**wire, "t": math.nan}, ErrorCode.NOT_FINITE)
    assert m.type_for_key("operator/command") is m.Command


def test_type_for_key():
    for msg in examples():
        if msg.KEY is not None and not isinstance(msg, m.EdfTile):
            assert m.type_for_key(msg.KEY) is type(msg)
    assert m.type_for_key("alive/sim") is None


# -- fuzzing: garbage never escapes as anything but DecodeError ------------------------------

def _random_value(rnd: random.Random, depth=0):
    kinds = ["int", "float", "str", "bytes", "none", "bool", "list", "map", "nan"]
    k = rnd.choice(kinds if depth < 3 else kinds[:6])
    if k == "int":
        return rnd.choice([0, 1, -1, 2**63 - 1, -(2**63), rnd.randint(-1000, 1000)])
    if k == "float":
        return rnd.choice([0.0, -1e300, 1e300, rnd.uniform(-10, 10)])
    if k == "nan":
        return rnd.choice([math.nan, math.inf, -math.inf])
    if k == "str":
        return rnd.choice(["", "htp", "<f4", "ok", "x" * 50])
    if k == "bytes":
        return bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 40)))
    if k == "none":
        return None
    if k == "bool":
        return rnd.random() < 0.5
    if k == "list":
        return [_random_value(rnd, depth + 1) for _ in range(rnd.randint(0, 5))]
    return {rnd.choice(["dtype", "shape", "data", "p", "q", "t0", "dt", "ctrl", "degree"]): _random_value(rnd, depth + 1)
            for _ in range(rnd.randint(0, 4))}


def _decode_or_decode_error(cls, data):
    try:
        m.decode(cls, data)
    except DecodeError as exc:
        assert isinstance(exc.code, ErrorCode)


@pytest.mark.parametrize("cls", list(REQUIRED), ids=lambda c: c.__name__)
def test_random_bytes_only_raise_decode_error(cls):
    rnd = random.Random(hash(cls.__name__) & 0xFFFF)
    for _ in range(300):
        _decode_or_decode_error(cls, bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 64))))


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_mutated_fields_only_raise_decode_error(msg):
    rnd = random.Random(7)
    base = msg.to_wire()
    for _ in range(400):
        wire = dict(base)
        for key in rnd.sample(sorted(wire), k=rnd.randint(1, 3)):
            wire[key] = _random_value(rnd)
        _decode_or_decode_error(type(msg), msgpack.packb(wire, use_bin_type=True))


@pytest.mark.filterwarnings("error::RuntimeWarning")     # no overflow on the way to the error either
@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_truncated_and_bit_flipped_payloads_only_raise_decode_error(msg):
    rnd = random.Random(3)
    data = m.encode(msg)
    for n in range(0, len(data), max(1, len(data) // 40)):
        _decode_or_decode_error(type(msg), data[:n])
    for _ in range(200):
        b = bytearray(data)
        i = rnd.randrange(len(b))
        b[i] ^= 1 << rnd.randrange(8)
        _decode_or_decode_error(type(msg), bytes(b))
