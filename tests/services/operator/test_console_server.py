"""ConsoleServer over real sockets (aiohttp client, no browser): access rules, validation
of every WebSocket message, newest-only frame delivery, restart."""
import asyncio
import json
import queue
import threading

import aiohttp
import pytest

from services.operator.console import ConsoleConfig, ConsoleServer, generate_token
from services.operator.console.protocol import RejectReason, decode_frame

pytestmark = pytest.mark.timeout(60)

TOKEN = "t0ken-for-the-console-tests"


def frame_meta(seq, width=8, height=8):
    return {"seq": seq, "t": seq * 0.1, "width": width, "height": height, "format": "jpeg"}


def run(coro):
    return asyncio.run(coro)


async def receive_until(ws, predicate, timeout=5.0):
    """Messages received until one satisfies ``predicate`` (that one included)."""
    got = []
    async with asyncio.timeout(timeout):
        while True:
            msg = await ws.receive()
            if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
                raise ConnectionError(f"closed: {msg}")
            got.append(msg)
            if predicate(msg):
                return got


def is_json(kind):
    return lambda m: m.type == aiohttp.WSMsgType.TEXT and json.loads(m.data)["type"] == kind


@pytest.fixture
def server():
    clicks, commands = queue.Queue(), queue.Queue()
    srv = ConsoleServer(port=0, on_click=lambda u, v, s: clicks.put((u, v, s)), on_command=commands.put)
    srv.clicks, srv.commands = clicks, commands
    srv.start()
    yield srv
    srv.stop()


def ws_url(srv, token=None):
    base = srv.url.split("?")[0].replace("http://", "ws://") + "ws"
    return base + (f"?token={token}" if token else "")


@pytest.mark.parametrize("bind", ["0.0.0.0", "192.168.1.20", "::", "example.org"])
def test_reachable_bind_without_token_refuses_to_start(bind):
    with pytest.raises(ValueError, match="token"):
        ConsoleServer(bind=bind, port=0)


@pytest.mark.parametrize("bind", ["127.0.0.1", "localhost", "::1", "127.0.0.5"])
def test_loopback_bind_needs_no_token(bind):
    ConsoleServer(bind=bind, port=0)  # constructing is enough: no error


def test_short_token_is_refused():
    with pytest.raises(ValueError, match="at least"):
        ConsoleServer(bind="0.0.0.0", port=0, token="short")
    assert len(generate_token()) >= 16


def test_token_guards_page_websocket_and_stats():
    srv = ConsoleServer(bind="0.0.0.0", port=0, token=TOKEN).start()
    try:
        assert srv.url.endswith(f"?token={TOKEN}")
        base = f"http://127.0.0.1:{srv.url.split(':')[2].split('/')[0]}"

        async def probe():
            async with aiohttp.ClientSession() as http:
                codes = {}
                for name, path in [("page_none", "/"), ("page_wrong", "/?token=" + "x" * 20),
                                   ("page_right", f"/?token={TOKEN}"), ("ws_none", "/ws"),
                                   ("stats_none", "/stats"), ("static", "/static/app.js")]:
                    async with http.get(base + path) as resp:
                        codes[name] = resp.status
                        if name == "page_right":
                            assert "HTP operator console" in await resp.text()
                            assert resp.headers["X-Frame-Options"] == "DENY"
                async with http.ws_connect(f"{base.replace('http', 'ws')}/ws?token={TOKEN}") as ws:
                    await receive_until(ws, is_json("hello"))
                return codes

        codes = run(probe())
        assert codes == {"page_none": 401, "page_wrong": 401, "page_right": 200, "ws_none": 401,
                         "stats_none": 401, "static": 200}
        assert srv.stats()["auth_failures"] == 4
    finally:
        srv.stop()


def test_cross_origin_websocket_is_refused(server):
    async def probe():
        async with aiohttp.ClientSession() as http:
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await http.ws_connect(ws_url(server), headers={"Origin": "http://evil.example"})
            assert info.value.status == 403
            host = server.url.split("/")[2]
            async with http.ws_connect(ws_url(server), headers={"Origin": f"http://{host}"}) as ws:
                await receive_until(ws, is_json("hello"))

    run(probe())


BAD_MESSAGES = [
    ("not json at all", RejectReason.MALFORMED_JSON),
    ('{"type": "click", "u": NaN, "v": 0.1, "frame_seq": 1}', RejectReason.MALFORMED_JSON),
    ("[1, 2, 3]", RejectReason.NOT_AN_OBJECT),
    ('{"type": "warp"}', RejectReason.UNKNOWN_TYPE),
    ('{"type": "click", "u": 0.5}', RejectReason.MISSING_FIELD),
    ('{"type": "click", "u": "left", "v": 0.5, "frame_seq": 1}', RejectReason.WRONG_TYPE),
    ('{"type": "click", "u": 1.5, "v": 0.5, "frame_seq": 1}', RejectReason.OUT_OF_RANGE),
    (json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": 1, "pad": "x" * 8000}), RejectReason.OVERSIZE),
    (b"\x00\x01binary", RejectReason.BINARY),
]


def test_malformed_messages_are_rejected_counted_and_the_connection_keeps_working(server):
    server.publish_frame(b"\xff\xd8fake-jpeg", frame_meta(5))

    async def session():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(ws_url(server)) as ws:
                errors = []
                for data, _ in BAD_MESSAGES:
                    await (ws.send_bytes(data) if isinstance(data, bytes) else ws.send_str(data))
                    got = await receive_until(ws, is_json("error"))
                    errors.append(json.loads(got[-1].data)["reason"])
                await ws.send_str(json.dumps({"type": "click", "u": 0.25, "v": 0.75, "frame_seq": 5}))
                await receive_until(ws, is_json("click_ack"))
                return errors

    errors = run(session())
    assert errors == [reason.value for _, reason in BAD_MESSAGES]
    assert server.clicks.get(timeout=5) == (0.25, 0.75, 5)
    stats = server.stats()
    expected = {reason.value: 0 for reason in RejectReason}
    for _, reason in BAD_MESSAGES:
        expected[reason.value] += 1
    assert stats["rejected"] == expected
    assert stats["rejected_total"] == len(BAD_MESSAGES)
    assert stats["clicks"] == 1


def test_a_message_above_the_hard_limit_drops_only_that_connection(server):
    async def session():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(ws_url(server)) as ws:
                await ws.send_str("x" * (server.config.max_message_bytes * 32))
                msg = await ws.receive(timeout=5)
                while msg.type == aiohttp.WSMsgType.TEXT:
                    msg = await ws.receive(timeout=5)
                assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            async with http.ws_connect(ws_url(server)) as ws:  # the server still serves
                await ws.send_str(json.dumps({"type": "command", "name": "start"}))
                await ws.send_str(json.dumps({"type": "command", "name": "pause"}))
                await asyncio.sleep(0.2)

    run(session())
    assert server.commands.get(timeout=5) == "start"
    assert server.commands.get(timeout=5) == "pause"
    assert server.stats()["rejected"]["oversize"] == 1


def test_a_failing_callback_is_counted_and_later_clicks_still_arrive():
    calls = queue.Queue()

    def on_click(u, v, seq):
        calls.put(seq)
        if seq == 1:
            raise RuntimeError("node bug")

    srv = ConsoleServer(port=0, on_click=on_click).start()
    try:
        async def session():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(ws_url(srv)) as ws:
                    for seq in (1, 2):
                        await ws.send_str(json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": seq}))
                        await receive_until(ws, is_json("click_ack"))

        run(session())
        assert [calls.get(timeout=5), calls.get(timeout=5)] == [1, 2]
        srv.stop()  # drains the callback worker
        assert srv.stats()["callback_errors"] == 1
    finally:
        srv.stop()


def test_clicks_faster_than_the_limit_are_rejected():
    clicks = queue.Queue()
    srv = ConsoleServer(port=0, on_click=lambda *a: clicks.put(a), config=ConsoleConfig(max_clicks_per_s=5)).start()
    try:
        async def session():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(ws_url(srv)) as ws:
                    for seq in range(12):
                        await ws.send_str(json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": seq}))
                    await asyncio.sleep(0.3)

        run(session())
        stats = srv.stats()
        assert stats["clicks"] + stats["rejected"]["rate_limited"] == 12
        assert 5 <= stats["clicks"] < 12
    finally:
        srv.stop()


def test_a_browser_that_does_not_acknowledge_gets_only_the_newest_frame():
    """Frames are never queued: with the window full, newer frames replace the waiting one,
    and after an ack the browser gets the newest frame, not the next stale one."""
    srv = ConsoleServer(port=0, config=ConsoleConfig(frame_window=2, frame_ack_timeout_s=60)).start()
    try:
        async def session():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(ws_url(srv)) as ws:
                    await receive_until(ws, is_json("hello"))
                    seqs = []
                    for seq in range(40):
                        srv.publish_frame(b"\xff\xd8" + bytes([seq]) * 100, frame_meta(seq))
                        await asyncio.sleep(0.005)
                    try:  # everything the server sends without acks
                        async with asyncio.timeout(0.5):
                            while True:
                                msg = await ws.receive()
                                if msg.type == aiohttp.WSMsgType.BINARY:
                                    seqs.append(decode_frame(msg.data)[0]["seq"])
                    except TimeoutError:
                        pass
                    assert len(seqs) == 2, seqs
                    await ws.send_str(json.dumps({"type": "frame_ack", "seq": seqs[0]}))
                    got = await receive_until(ws, lambda m: m.type == aiohttp.WSMsgType.BINARY)
                    header, body = decode_frame(got[-1].data)
                    return seqs, header, body

        seqs, header, body = run(session())
        assert seqs == sorted(seqs)
        assert header["seq"] == 39 and body == b"\xff\xd8" + bytes([39]) * 100
        stats = srv.stats()
        assert stats["frames_sent"] == 3
        assert stats["frames_skipped"] == 39 - 2
    finally:
        srv.stop()


def test_a_new_browser_gets_the_latest_state_at_once(server):
    server.publish_status({"speed": 4.3, "planner_status": "ok", "last_replan_ms": 26.3})
    server.publish_map({"world_size": [55, 40, 5], "gates": [[10, 5, 0.5]]})
    server.publish_frame(b"\xff\xd8one", frame_meta(1))
    server.publish_frame(b"\xff\xd8two", frame_meta(2))

    async def session():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(ws_url(server)) as ws:
                return await receive_until(ws, lambda m: m.type == aiohttp.WSMsgType.BINARY)

    got = run(session())
    kinds = [json.loads(m.data)["type"] for m in got if m.type == aiohttp.WSMsgType.TEXT]
    assert kinds[0] == "hello" and {"status", "map"} <= set(kinds)
    assert decode_frame(got[-1].data)[0]["seq"] == 2


def test_publishing_rejects_bad_input_without_touching_the_stream(server):
    with pytest.raises(ValueError, match="format"):
        server.publish_frame(b"\xff\xd8", {**frame_meta(1), "format": "bmp"})
    with pytest.raises(ValueError, match="mapping"):
        server.publish_status([("speed", 1.0)])
    with pytest.raises(ValueError):
        server.publish_map({"gates": object()})
    assert server.stats()["frames_published"] == 0


def test_restart_on_the_same_port_and_port_in_use_is_an_error():
    srv = ConsoleServer(port=0).start()
    port = int(srv.url.split(":")[2].split("/")[0])
    with pytest.raises(OSError):
        ConsoleServer(port=port).start()
    srv.stop()
    again = ConsoleServer(port=port).start()
    try:
        assert f":{port}/" in again.url
    finally:
        again.stop()
    srv.start()  # the same object can serve again
    srv.stop()
    srv.stop()  # twice is harmless


def test_publishing_from_many_threads_while_browsers_come_and_go(server):
    stop = threading.Event()

    def publisher(offset):
        seq = offset
        while not stop.is_set():
            server.publish_frame(b"\xff\xd8" + bytes(200), frame_meta(seq))
            server.publish_status({"t": seq * 0.1})
            seq += 10

    threads = [threading.Thread(target=publisher, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()

    async def browsers():
        async with aiohttp.ClientSession() as http:
            for _ in range(5):
                async with http.ws_connect(ws_url(server)) as ws:
                    got = await receive_until(ws, lambda m: m.type == aiohttp.WSMsgType.BINARY)
                    await ws.send_str(json.dumps({"type": "frame_ack", "seq": decode_frame(got[-1].data)[0]["seq"]}))

    try:
        run(browsers())
    finally:
        stop.set()
        for t in threads:
            t.join()
    stats = server.stats()
    assert stats["connections"] == 5 and stats["rejected_total"] == 0


def test_plain_http_to_the_websocket_path_is_a_client_error(server):
    async def probe():
        async with aiohttp.ClientSession() as http:
            async with http.get(ws_url(server).replace("ws://", "http://")) as resp:
                status = resp.status
            async with http.ws_connect(ws_url(server)) as ws:  # still serving
                await receive_until(ws, is_json("hello"))
            return status

    assert 400 <= run(probe()) < 500


def test_a_connection_that_keeps_breaking_the_rules_is_closed_and_others_are_not():
    srv = ConsoleServer(port=0, config=ConsoleConfig(max_rejects_per_connection=5)).start()
    try:
        async def session():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(ws_url(srv)) as good, http.ws_connect(ws_url(srv)) as bad:
                    for _ in range(10):
                        if bad.closed:
                            break
                        await bad.send_str("{oops")
                    msg = await bad.receive(timeout=5)
                    while msg.type == aiohttp.WSMsgType.TEXT:
                        msg = await bad.receive(timeout=5)
                    assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
                    assert bad.close_code == 1008
                    await good.send_str(json.dumps({"type": "command", "name": "start"}))
                    await good.send_str("{oops")
                    await receive_until(good, is_json("error"))
                    assert not good.closed

        run(session())
        assert srv.stats()["rejected"]["malformed_json"] == 6
    finally:
        srv.stop()


def test_a_burst_of_publishes_queues_one_wake_up_per_stream_on_the_loop(server):
    """Publishers on other threads must not flood the event loop: while the loop is busy,
    10,000 publishes of one stream leave a single wake-up queued, which sends the newest."""
    marks = []
    original = server._mark_all
    server._mark_all = lambda stream: (marks.append(stream), original(stream))
    gate = threading.Event()
    server._loop.call_soon_threadsafe(gate.wait, 5.0)  # hold the loop
    for seq in range(10_000):
        server.publish_status({"t": seq * 0.1})
        server.publish_frame(b"\xff\xd8" + bytes(20), frame_meta(seq))
    gate.set()

    async def newest():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(ws_url(server)) as ws:
                got = await receive_until(ws, is_json("status"))
                return json.loads(got[-1].data)

    status = run(newest())
    assert sorted(marks) == ["frame", "status"]
    assert status["t"] == pytest.approx(9999 * 0.1)
