"""The console's wire protocol: every browser message is validated, nothing else gets through."""
import json

import numpy as np
import pytest

from services.operator.console.protocol import (
    Click,
    Command,
    CommandName,
    FrameAck,
    FrameMeta,
    ImageFormat,
    RejectReason,
    Rejected,
    decode_frame,
    encode_frame,
    parse_client_message,
    to_json_message,
)


def reason_of(data, **kw):
    with pytest.raises(Rejected) as info:
        parse_client_message(data, **kw)
    return info.value.reason


@pytest.mark.parametrize("u, v", [(0.0, 0.0), (1.0, 1.0), (0.25, 0.75), (0, 1)])
def test_click_inside_the_unit_square_is_accepted(u, v):
    msg = parse_client_message(json.dumps({"type": "click", "u": u, "v": v, "frame_seq": 7}))
    assert msg == Click(float(u), float(v), 7)
    assert isinstance(msg.u, float) and isinstance(msg.v, float)


def test_unknown_keys_are_ignored():
    msg = parse_client_message(json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": 1, "button": 0}))
    assert msg == Click(0.5, 0.5, 1)


@pytest.mark.parametrize(
    "fields, reason",
    [
        ({"u": -0.001, "v": 0.5}, RejectReason.OUT_OF_RANGE),
        ({"u": 0.5, "v": 1.0001}, RejectReason.OUT_OF_RANGE),
        ({"u": 1e308 * 10, "v": 0.5}, RejectReason.MALFORMED_JSON),  # json.dumps writes Infinity
        ({"u": True, "v": 0.5}, RejectReason.WRONG_TYPE),
        ({"u": "0.5", "v": 0.5}, RejectReason.WRONG_TYPE),
        ({"u": [0.5], "v": 0.5}, RejectReason.WRONG_TYPE),
        ({"u": None, "v": 0.5}, RejectReason.WRONG_TYPE),
        ({"v": 0.5}, RejectReason.MISSING_FIELD),
        ({"u": 0.5, "v": 0.5, "frame_seq": -1}, RejectReason.OUT_OF_RANGE),
        ({"u": 0.5, "v": 0.5, "frame_seq": 2**63}, RejectReason.OUT_OF_RANGE),
        ({"u": 0.5, "v": 0.5, "frame_seq": 3.0}, RejectReason.WRONG_TYPE),
        ({"u": 0.5, "v": 0.5, "frame_seq": False}, RejectReason.WRONG_TYPE),
        ({"u": 0.5, "v": 0.5, "frame_seq": None}, RejectReason.WRONG_TYPE),
    ],
)
def test_bad_clicks_are_rejected_with_the_rule_they_break(fields, reason):
    message = {"type": "click", "frame_seq": 3, **fields}
    assert reason_of(json.dumps(message)) is reason


@pytest.mark.parametrize(
    "text, reason",
    [
        ('{"type": "click", "u": NaN, "v": 0.5, "frame_seq": 1}', RejectReason.MALFORMED_JSON),
        ('{"type": "click", "u": -Infinity, "v": 0.5, "frame_seq": 1}', RejectReason.MALFORMED_JSON),
        ('{"type": "click", "u": 0.5,', RejectReason.MALFORMED_JSON),
        ("", RejectReason.MALFORMED_JSON),
        (b"\xff\xfe{}", RejectReason.MALFORMED_JSON),
        ("[1, 2]", RejectReason.NOT_AN_OBJECT),
        ('"click"', RejectReason.NOT_AN_OBJECT),
        ("null", RejectReason.NOT_AN_OBJECT),
        ('{"u": 0.5}', RejectReason.MISSING_FIELD),
        ('{"type": "teleport", "x": 1}', RejectReason.UNKNOWN_TYPE),
        ('{"type": 5}', RejectReason.UNKNOWN_TYPE),
        ('{"type": "command"}', RejectReason.MISSING_FIELD),
        ('{"type": "command", "name": 1}', RejectReason.WRONG_TYPE),
        ('{"type": "command", "name": "self_destruct"}', RejectReason.OUT_OF_RANGE),
        ('{"type": "frame_ack", "seq": "3"}', RejectReason.WRONG_TYPE),
    ],
)
def test_malformed_messages_are_rejected(text, reason):
    assert reason_of(text) is reason


def test_oversize_is_rejected_before_parsing():
    padded = json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": 1, "pad": "x" * 5000})
    assert reason_of(padded) is RejectReason.OVERSIZE
    assert parse_client_message(padded, max_bytes=len(padded)) == Click(0.5, 0.5, 1)
    # the limit counts UTF-8 bytes, not characters
    wide = json.dumps({"type": "frame_ack", "seq": 1, "pad": "\u00e9" * 600}, ensure_ascii=False)
    assert len(wide) < 1000 < len(wide.encode())
    assert reason_of(wide, max_bytes=1000) is RejectReason.OVERSIZE


def test_deep_nesting_is_malformed_not_a_crash():
    assert reason_of("[" * 100_000 + "]" * 100_000, max_bytes=10**6) is RejectReason.MALFORMED_JSON


def test_commands_and_acks():
    assert parse_client_message('{"type": "command", "name": "start"}') == Command(CommandName.START)
    assert parse_client_message('{"type": "command", "name": "pause"}') == Command(CommandName.PAUSE)
    assert parse_client_message('{"type": "frame_ack", "seq": 12}') == FrameAck(12)


def _random_json(rng, depth=0):
    kind = rng.integers(0, 8 if depth < 3 else 5)
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(0, 2))
    if kind == 2:
        return int(rng.integers(-(2**40), 2**40)) * int(rng.choice([1, 2**30]))
    if kind == 3:
        return float(rng.normal() * 10.0 ** rng.integers(-3, 5))
    if kind == 4:
        return "".join(chr(c) for c in rng.integers(32, 0x2FF, size=rng.integers(0, 8)))
    if kind == 5:
        return [_random_json(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    keys = ["type", "u", "v", "frame_seq", "name", "seq", "x"]
    obj = {str(rng.choice(keys)): _random_json(rng, depth + 1) for _ in range(rng.integers(0, 6))}
    if kind == 7:
        obj["type"] = str(rng.choice(["click", "command", "frame_ack", "nope"]))
    return obj


def test_fuzzed_messages_are_either_valid_or_rejected():
    """Random JSON and random byte damage: the parser returns a typed message whose fields
    obey the rules, or raises Rejected; never anything else."""
    rng = np.random.default_rng(6)
    outcomes = {"ok": 0, "rejected": 0}
    for _ in range(3000):
        text = json.dumps(_random_json(rng))
        if rng.random() < 0.3 and text:  # corrupt a byte
            raw = bytearray(text.encode())
            raw[rng.integers(0, len(raw))] = int(rng.integers(0, 256))
            data = bytes(raw)
        else:
            data = text
        try:
            msg = parse_client_message(data)
        except Rejected as rejected:
            assert isinstance(rejected.reason, RejectReason)
            outcomes["rejected"] += 1
            continue
        outcomes["ok"] += 1
        if isinstance(msg, Click):
            assert 0.0 <= msg.u <= 1.0 and 0.0 <= msg.v <= 1.0 and msg.frame_seq >= 0
        elif isinstance(msg, FrameAck):
            assert msg.seq >= 0
        else:
            assert isinstance(msg, Command) and isinstance(msg.name, CommandName)
    assert outcomes["rejected"] > 0


def test_frame_packet_round_trip():
    meta = FrameMeta.from_mapping({"seq": np.int64(42), "t": np.float32(1.5), "width": 640, "height": 480,
                                   "format": "JPG", "stamp_ns": 123})
    assert meta.format is ImageFormat.JPEG
    image = bytes(range(256)) * 10
    header, body = decode_frame(encode_frame(image, meta))
    assert body == image
    assert header == {"seq": 42, "t": 1.5, "width": 640, "height": 480, "format": "jpeg", "stamp_ns": 123}


@pytest.mark.parametrize(
    "bad",
    [
        {"seq": -1}, {"seq": 1.5}, {"seq": True}, {"t": float("nan")}, {"width": 0}, {"height": 1.5},
        {"format": "gif"}, {"format": None},
    ],
)
def test_bad_frame_meta_is_a_clear_value_error(bad):
    meta = {"seq": 1, "t": 0.0, "width": 64, "height": 48, "format": "png", **bad}
    with pytest.raises(ValueError, match=next(iter(bad))):
        FrameMeta.from_mapping(meta)


def test_frame_meta_needs_every_field():
    with pytest.raises(ValueError, match="missing"):
        FrameMeta.from_mapping({"seq": 1, "t": 0.0})


def test_frame_image_must_be_bytes():
    meta = FrameMeta.from_mapping({"seq": 1, "t": 0.0, "width": 64, "height": 48, "format": "png"})
    with pytest.raises(ValueError, match="bytes"):
        encode_frame(np.zeros((48, 64, 3), np.uint8), meta)
    with pytest.raises(ValueError, match="bytes"):
        encode_frame(b"", meta)


def test_json_messages_accept_numpy_and_turn_non_finite_into_null():
    msg = json.loads(to_json_message("map", {
        "trajectory": np.arange(6, dtype=np.float32).reshape(3, 2),
        "vehicle": (np.float64(1.5), np.int32(2), float("nan")),
        "speed": float("inf"),
    }))
    assert msg == {"type": "map", "trajectory": [[0, 1], [2, 3], [4, 5]], "vehicle": [1.5, 2, None], "speed": None}


@pytest.mark.parametrize("payload", [{1: "x"}, {"x": object()}, {"x": {1, 2}}, [("a", 1)]])
def test_json_messages_refuse_what_json_cannot_carry(payload):
    with pytest.raises(ValueError):
        to_json_message("status", payload)
