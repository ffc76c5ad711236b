"""`htp up`: every service its own process with its own log, all liveliness tokens up, and
a clean stop of all of them on Ctrl-C (SIGINT)."""
from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import pytest

from common import transport as tr

pytestmark = pytest.mark.timeout(180)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_up_starts_everything_and_stops_cleanly_on_ctrl_c(htp_up):
    run = htp_up("none", until=("all services alive", "did not come up"))
    proc, ep, ns, logs, out = run.proc, run.ep, run.ns, run.logs, run.out
    assert "all services alive" in out, out
    children = _children(proc.pid)
    assert len(children) == 5, children
    for name in ("router", "sim", "mapper", "planner", "operator"):
        assert (logs / f"{name}.log").stat().st_size > 0
    with tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns=ns), "probe") as probe:
        assert probe.alive_services(timeout=2.0) >= {"router", "sim", "mapper", "planner", "operator"}
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, rest
    assert "stopped" in rest
    for pid in children:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
