"""``htp bench latency``: its planner variant reaches every flight, a bad one is refused before
anything starts, and the table lists the nodes' latency parts."""
from __future__ import annotations

import argparse

import pytest

from deploy import bench_latency, fly


def _args(tmp_path, *extra):
    p = argparse.ArgumentParser()
    bench_latency.add_arguments(p)
    return p.parse_args(["--runs", "2", "--out", str(tmp_path), *extra])


@pytest.mark.parametrize("flag, item", [("--planner-set", "request_budget_ms=-1"), ("--sim-set", "fpv_uptilt_deg=95"),
                                        ("--operator-set", "guidance.t_pred=0"), ("--pilot-set", "nope=1")])
def test_a_bad_variant_is_refused_before_anything_flies(tmp_path, monkeypatch, capsys, flag, item):
    monkeypatch.setattr(fly, "fly_processes", lambda a: pytest.fail("flew"))
    with pytest.raises(SystemExit) as exc:
        bench_latency.run(_args(tmp_path, flag, item))
    assert exc.value.code == 2
    assert f"htp bench latency: {flag}" in capsys.readouterr().err


def test_the_variant_reaches_every_flight_and_the_parts_are_tabled(tmp_path, monkeypatch, capsys):
    seen, recorded = [], []

    def fake_fly(a):
        seen.append((a.seed, tuple(a.planner_set), tuple(a.sim_set)))
        recorded.append(a.record)
        return {"seed": a.seed, "gates_passed": 10, "gates_total": 10, "collisions": 0, "finished": True,
                "replans": 5, "wall_time_s": 1.0,
                "latency_samples_ms": {"click_to_reply": [5.0, 7.0], "planner_queue": [0.5], "reply_transport": [1.0]}}

    monkeypatch.setattr(fly, "fly_processes", fake_fly)
    assert bench_latency.run(_args(tmp_path, "--planner-set", "request_budget_ms=0", "--seed", "3",
                                   "--sim-set", "fpv_uptilt_deg=0")) == 0
    assert seen == [(3, ("request_budget_ms=0",), ("fpv_uptilt_deg=0",)),
                    (4, ("request_budget_ms=0",), ("fpv_uptilt_deg=0",))]
    captured = capsys.readouterr()
    out = captured.out
    # a progress bar over the flights, on stderr, naming the last one flown
    assert "bench latency" in captured.err and "2/2" in captured.err and "seed 4: gates 10/10" in captured.err
    assert "planner request_budget_ms=0, sim fpv_uptilt_deg=0" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.strip()}
    assert rows["click_to_reply"][1:3] == ["4", "6.0"]      # n, median over both flights
    assert rows["planner_queue"][1] == "2" and rows["reply_transport"][1] == "2"
    assert rows["operator_send"][1] == "0"                   # a part no flight measured: a dash row
    assert recorded == [None, None]                          # no session recorded unless asked
    # --sessions: each flight records its session beside its report (FPV and depth left out)
    recorded.clear()
    assert bench_latency.run(_args(tmp_path, "--sessions")) == 0
    assert recorded == [tmp_path / "run0.mcap", tmp_path / "run1.mcap"]
