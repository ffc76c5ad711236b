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
