"""Operator node with the console (no browser, an aiohttp WebSocket client plays the page):
the start / pause buttons become ``operator/command`` messages on Zenoh."""
from __future__ import annotations

import argparse
import asyncio
import json
import threading
import time

import aiohttp
import pytest

from common import messages as m
from common import transport as tr
from services.operator import node as operator_node

pytestmark = pytest.mark.timeout(120)
SCENARIO = "services/sim/scenarios/short_course_changed.toml"


def _args(*extra):
    p = argparse.ArgumentParser()
    operator_node.add_arguments(p)
    return p.parse_args(["--scenario", SCENARIO, "--pilot", "console", *extra])


@pytest.fixture
def console_operator():
    ep, ns, port = tr.loopback_endpoint(), "toc", tr.free_port()
    args = _args("--listen", ep, "--ns", ns, "--console-port", str(port))
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=operator_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
    th.start()
    client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
    assert not tr.wait_for_services(client.session, ns, {"operator"}, timeout=20.0)
    yield client, port
    client.close()
    shutdown.request("test over")
    th.join(20)
    assert not th.is_alive()


async def _press(port: int, names: list[str]) -> None:
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(f"ws://127.0.0.1:{port}/ws") as ws:
            for name in names:
                await ws.send_str(json.dumps({"type": "command", "name": name}))
            await asyncio.sleep(0.3)


def test_console_start_and_pause_are_published_as_commands(console_operator):
    client, port = console_operator
    got = []
    lock = threading.Lock()

    def keep(msg, key, ns):
        with lock:
            got.append((msg, key))

    client.subscribe(m.Command, keep)
    state = client.publisher(m.State)
    time.sleep(0.5)
    state.send(m.State(t=2.5, p=[1.0, 1.0, 1.0], v=[0.0] * 3, a=[0.0] * 3, q=[1.0, 0, 0, 0], w=[0.0] * 3, seq=0))
    time.sleep(0.3)
    asyncio.run(_press(port, ["start", "pause", "start"]))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(got) < 3:
        time.sleep(0.05)
    with lock:
        cmds = [c for c, _ in got]
        keys = {k for _, k in got}
    assert [c.name for c in cmds] == [m.CommandName.START, m.CommandName.PAUSE, m.CommandName.START]
    assert [c.seq for c in cmds] == [0, 1, 2]
    assert keys == {client.keys.key("operator/command")}
    assert all(c.t == 2.5 and c.stamp_ns > 0 for c in cmds), "stamped with the latest sim time"


# -- access off loopback: a generated token, or a clean refusal ------------------------------

def test_console_token_rules():
    assert operator_node.console_token("127.0.0.1", None) == (None, False)
    assert operator_node.console_token("localhost", None, no_token=True) == (None, False)
    given = "a-token-of-enough-length"
    assert operator_node.console_token("0.0.0.0", given) == (given, False)
    token, generated = operator_node.console_token("192.168.1.20", None)
    assert generated and len(token) >= 16 and token != operator_node.console_token("192.168.1.20", None)[0]
    with pytest.raises(ValueError, match="without an access token"):
        operator_node.console_token("0.0.0.0", None, no_token=True)
    with pytest.raises(ValueError, match="at least"):
        operator_node.console_token("0.0.0.0", "short")
    with pytest.raises(ValueError, match="exclude"):
        operator_node.console_token("0.0.0.0", given, no_token=True)


def test_off_loopback_without_a_token_on_request_exits_cleanly(capsys):
    args = _args("--listen", tr.loopback_endpoint(), "--ns", "toc2", "--console-bind", "0.0.0.0",
                 "--console-port", "0", "--console-no-token")
    assert operator_node.run(args, shutdown=tr.Shutdown(install=False)) == 2
    err = capsys.readouterr().err
    assert "without an access token" in err and "Traceback" not in err


def test_off_loopback_the_operator_generates_a_token_and_prints_the_url_with_it(capsys):
    # Bound to every interface for a few seconds, guarded by the generated token.
    ep, port = tr.loopback_endpoint(), tr.free_port()
    args = _args("--listen", ep, "--ns", "toc3", "--console-bind", "0.0.0.0", "--console-port", str(port))
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=operator_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
    th.start()
    try:
        url = None
        deadline = time.monotonic() + 20
        out = ""
        while time.monotonic() < deadline and url is None:
            out += capsys.readouterr().out
            for line in out.splitlines():
                if "htp operator console:" in line:
                    url = line.split("htp operator console:", 1)[1].strip()
            time.sleep(0.05)
        assert url is not None and "?token=" in url, out
        token = url.split("?token=", 1)[1]
        assert len(token) >= 16 and f":{port}/" in url

        async def fetch(query):
            async with aiohttp.ClientSession() as http:
                async with http.get(f"http://127.0.0.1:{port}/{query}") as resp:
                    return resp.status

        assert asyncio.run(fetch("")) == 401
        assert asyncio.run(fetch(f"?token={token}")) == 200
    finally:
        shutdown.request("test over")
        th.join(20)
    assert not th.is_alive()


def test_console_port_in_use_exits_cleanly(capsys):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        args = _args("--listen", tr.loopback_endpoint(), "--ns", "toc4", "--console-port", str(port))
        assert operator_node.run(args, shutdown=tr.Shutdown(install=False)) == 2
    err = capsys.readouterr().err
    assert "cannot serve" in err and "Traceback" not in err


def test_the_last_command_is_resent_so_a_late_subscriber_still_gets_it(console_operator):
    """A put reaches only the subscribers matched when it is sent: a sim that starts after the
    button press must still learn that the mission was started (the operator re-sends it)."""
    client, port = console_operator
    asyncio.run(_press(port, ["pause", "start"]))
    late = []
    lock = threading.Lock()

    def keep(msg, key, ns):
        with lock:
            late.append(msg)

    time.sleep(0.2)
    client.subscribe(m.Command, keep)   # subscribes after both presses
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(late) < 2:
        time.sleep(0.05)
    with lock:
        got = list(late)
    assert len(got) >= 2, "the latched command was not re-sent"
    assert {c.name for c in got} == {m.CommandName.START}, "only the last command is re-sent"
    assert {c.seq for c in got} == {1}, "a re-send is the same command, not a new one"


@pytest.mark.parametrize("flag", ["--command-repeat", "--replan-timeout"])
def test_negative_or_non_finite_periods_are_refused(flag, capsys):
    for bad in ("-1", "nan"):
        assert operator_node.run(_args(flag, bad)) == 2
        assert flag in capsys.readouterr().err
