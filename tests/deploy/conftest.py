"""Shared fixtures of the deploy tests."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from common import transport as tr

REPO = Path(__file__).resolve().parents[2]


@dataclass
class UpRun:
    """One `htp up` process: its router endpoint, namespace, log folder and what it printed
    until the marker line (``out``)."""

    proc: subprocess.Popen
    ep: str
    ns: str
    logs: Path
    out: str


@pytest.fixture
def htp_up(tmp_path):
    """``htp_up(pilot, until=(markers...), ns_prefix="up")`` starts `htp up` on the short course
    (free router port, its own namespace, logs in tmp_path) and reads its output until a line
    holds one of the markers (150 s at most).  Whatever is still running is killed at teardown."""
    started: list[subprocess.Popen] = []

    def start(pilot: str, until: tuple[str, ...], ns_prefix: str = "up") -> UpRun:
        ep = tr.loopback_endpoint()
        ns = f"{ns_prefix}{os.getpid() % 10000}"
        logs = tmp_path / "logs"
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--scenario",
                                 "services/sim/scenarios/short_course_changed.toml", "--pilot", pilot,
                                 "--router", ep, "--ns", ns, "--logs", str(logs), "--console-port", "0"],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        started.append(proc)
        lines = []
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if any(marker in line for marker in until):
                break
        return UpRun(proc, ep, ns, logs, "".join(lines))

    yield start
    for proc in started:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
