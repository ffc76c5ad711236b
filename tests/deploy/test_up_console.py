"""`htp up` console options: bind / token passed on to the operator (a token generated off
loopback, stable across operator restarts), the URL printed is the operator's own, and
with the console pilot the sim waits for the page's start."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import transport as tr
from deploy import up

REPO = Path(__file__).resolve().parents[2]


def test_console_args():
    assert up.console_args("127.0.0.1", None) == ["--console-bind", "127.0.0.1"]
    given = "a-token-of-enough-length"
    assert up.console_args("0.0.0.0", given) == ["--console-bind", "0.0.0.0", "--console-token", given]
    out = up.console_args("0.0.0.0", None)
    assert out[:3] == ["--console-bind", "0.0.0.0", "--console-token"] and len(out[3]) >= 16
    assert up.console_args("localhost", None, no_token=True) == ["--console-bind", "localhost", "--console-no-token"]
    with pytest.raises(ValueError, match="without an access token"):
        up.console_args("0.0.0.0", None, no_token=True)


def test_up_refuses_no_token_off_loopback_before_starting_anything(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.cli", "up", "--console-bind", "0.0.0.0",
                          "--console-no-token", "--logs", str(tmp_path / "logs")], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "without an access token" in out.stdout and "Traceback" not in out.stderr
    assert not (tmp_path / "logs").exists()


def test_console_url_is_the_operators_own_from_the_current_run(tmp_path):
    group = up.ProcessGroup(tmp_path)
    log = group.log_path("operator")
    log.write_text("\n===== 2026-01-01 htp operator\nhtp operator console: http://127.0.0.1:1111/?token=old\n"
                   "\n===== 2026-01-02 htp operator\nstarting\n")
    # the previous run's URL is not this run's
    assert "not printed yet" in up._console_url(group, wait_s=0.2)
    with log.open("a") as f:
        f.write("htp operator console: http://127.0.0.1:2222/?token=new\n")
    assert up._console_url(group, wait_s=0.2) == "http://127.0.0.1:2222/?token=new"


@pytest.mark.timeout(180)
def test_up_with_the_console_pilot_prints_the_operator_url_and_the_sim_waits_for_start(htp_up):
    run = htp_up("console", until=("Ctrl-C stops everything",), ns_prefix="upc")
    proc, ep, ns, logs, out = run.proc, run.ep, run.ns, run.logs, run.out
    assert "all services alive" in out, out
    url = out.split("htp up: console at ", 1)[1].split()[0]
    operator_log = (logs / "operator.log").read_text()
    assert f"htp operator console: {url}" in operator_log
    assert url.startswith("http://127.0.0.1:") and not url.startswith("http://127.0.0.1:0/")
    assert "the mission starts from the page" in out
    # the sim clock is held at zero (state and FPV keep coming) until the page's start
    from common import messages as m

    with tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns=ns), "probe") as probe:
        states = []
        probe.subscribe(m.State, lambda msg, k, n: states.append(msg.t))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(states) < 5:
            time.sleep(0.05)
        time.sleep(0.5)
        assert len(states) >= 5 and set(states) == {0.0}, states[-5:]
        cmd = probe.publisher(m.Command, reliable_block=True)
        assert cmd.wait_for_subscribers(5)
        cmd.send(m.Command(t=0.0, seq=0, name=m.CommandName.START))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and states[-1] <= 0.2:
            time.sleep(0.05)
        assert states[-1] > 0.2
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, rest
