"""`htp up`: every service its own process with its own log, all liveliness tokens up, and
a clean stop of all of them on Ctrl-C (SIGINT)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import transport as tr

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(180)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_up_starts_everything_and_stops_cleanly_on_ctrl_c(tmp_path):
    ep = tr.loopback_endpoint()
    ns = f"up{os.getpid() % 10000}"
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--scenario",
                             "services/sim/scenarios/short_course_changed.toml", "--pilot", "none",
                             "--router", ep, "--ns", ns, "--logs", str(logs), "--console-port", "0"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines = []
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "all services alive" in line or "did not come up" in line:
                break
        out = "".join(lines)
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
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
