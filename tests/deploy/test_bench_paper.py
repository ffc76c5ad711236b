"""htp bench paper: rows with the contract keys, a table and the figures."""
import argparse
import json
import math

import pytest

from deploy import bench_paper

ROW_KEYS = {"mode", "total_time_s", "mean_speed_mps", "runs", "success_rate", "all_gates_rate", "opt_ms_mean",
            "opt_ms_median", "iterations_mean"}


def _check_bench(out, modes, runs, totals):
    data = json.loads((out / "bench.json").read_text())
    rows = data["rows"]
    assert {(r["mode"], r["total_time_s"]) for r in rows} == {(m, t) for m in modes for t in totals}
    for r in rows:
        assert ROW_KEYS <= set(r)
        assert r["runs"] == runs and r["failed_runs"] == 0
        assert 0.0 <= r["success_rate"] <= 1.0 and 0.0 <= r["all_gates_rate"] <= 1.0
        assert r["mean_speed_mps"] > 0
    assert not data["errors"]
    for name in data["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {"fig3a_top_view.png", "fig4_per_segment.png"} <= set(data["figures"])
    table = (out / "bench.md").read_text()
    assert table.count("\n| htp |") + table.count("\n| non_hg |") == len(rows)
    return data


@pytest.mark.timeout(900)
def test_small_bench_on_the_short_course(tmp_path):
    bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path, simplified_reps=3,
                      progress=False)
    data = _check_bench(tmp_path, ("htp", "non_hg"), 1, [10.0])
    s = data["simplified"]
    assert s["htp"]["opt_ms_median"] > 0 and s["non_hg"]["opt_ms_median"] > 0
    htp = next(r for r in data["rows"] if r["mode"] == "htp")
    assert htp["replans"] > 0
    # the table and figures can be rebuilt from the written reports alone
    again = bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path, simplified_reps=0,
                              progress=False, from_reports=True)
    assert again["rows"] == data["rows"]


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_quick_bench_cli(tmp_path):
    """``htp bench paper --quick``: soccer field at T = 35 s, two runs per mode, figures."""
    from services.cli import main

    assert main(["bench", "paper", "--quick", "--out", str(tmp_path)]) == 0
    data = _check_bench(tmp_path, ("htp", "non_hg"), 2, [35.0])
    assert "fig6_gate8.png" in data["figures"]


def test_aggregate_and_ratios_follow_the_reports():
    def rep(collided, gates, opts, iters, overlap=None):
        return {"collided": collided, "gates_passed": gates, "gates_total": 10, "finished": True, "collisions": int(collided),
                "mean_speed_mps": 4.3, "latency_ms": {}, "max_overlap_m": overlap,
                "replan_log": [{"status": "ok", "opt_ms": o, "iterations": i} for o, i in zip(opts, iters)]
                + [{"status": "busy", "opt_ms": 0.0, "iterations": 0}]}

    S = bench_paper.RunSpec
    results = [(S("htp", 35.0, 0), rep(False, 10, [1.0, 2.0], [10, 20]), None),
               (S("htp", 35.0, 1), rep(True, 9, [3.0], [30], overlap=0.05), None),
               (S("htp", 35.0, 2), rep(True, 9, [3.0], [30], overlap=0.45), None),
               (S("non_hg", 35.0, 0), rep(True, 7, [4.0, 6.0], [40, 60]), None),
               (S("non_hg", 35.0, 1), None, "boom")]
    rows = bench_paper.aggregate(results)
    htp = next(r for r in rows if r["mode"] == "htp")
    non = next(r for r in rows if r["mode"] == "non_hg")
    assert htp["runs"] == 3 and htp["success_rate"] == pytest.approx(1 / 3) and htp["all_gates_rate"] == pytest.approx(1 / 3)
    assert htp["opt_ms_mean"] == pytest.approx(2.25) and htp["opt_ms_median"] == pytest.approx(2.5)
    assert htp["iterations_mean"] == pytest.approx(22.5) and htp["replans"] == 4
    assert htp["overlap_m_median"] == pytest.approx(0.25)          # over the collided runs that measured it
    assert htp["clean_rate"] == pytest.approx(1 / 3)
    lo, hi = htp["clean_ci95"]
    assert lo < 1 / 3 < hi and htp["success_ci95"] == htp["clean_ci95"] and hi == pytest.approx(0.792, abs=1e-3)
    table = bench_paper.markdown_table(rows, None, bench_paper.ratios(rows),
                                       {"command": "htp bench paper", "date": "today", "machine": "here"})
    assert "| 3 | 33% (6-79) | 33% (6-79) | 33% (6-79) |" in table
    assert non["runs"] == 1 and non["failed_runs"] == 1 and non["success_rate"] == 0.0
    assert non["overlap_m_median"] is None                            # an old report without the key
    ratio = bench_paper.ratios(rows)
    assert ratio["opt_ms_median"] == pytest.approx(2.5 / 5.0)
    assert ratio["iterations_mean"] == pytest.approx(22.5 / 50.0)


def test_a_bad_planner_variant_is_refused_before_anything_flies(tmp_path, capsys):
    from services.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "paper", "--quick", "--out", str(tmp_path / "b"), "--planner-set", "replan.box=wide"])
    assert exc.value.code == 2
    assert "replan.box=wide" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
    with pytest.raises(ValueError, match="hg_time"):
        bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "c",
                          planner_settings=["replan.hg_time=soon"], progress=False)
    assert not (tmp_path / "c").exists()
    with pytest.raises(SystemExit) as exc:
        main(["bench", "paper", "--quick", "--out", str(tmp_path / "d"), "--sim-set", "fpv_uptilt_deg=95"])
    assert exc.value.code == 2 and "htp bench paper: --sim-set" in capsys.readouterr().err
    with pytest.raises(ValueError, match="fpv_uptilt_deg"):
        bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "e",
                          sim_settings=["fpv_uptilt_deg=nan"], progress=False)
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()


@pytest.fixture
def run_specs(monkeypatch):
    """The RunSpecs the bench would fly (none is flown: each run fails at once)."""
    seen = []

    def fake_run_one(spec, scenario, report_dir):
        seen.append(spec)
        raise RuntimeError("not flown in this test")

    monkeypatch.setattr(bench_paper, "run_one", fake_run_one)
    return seen


def test_the_planner_variant_reaches_every_run_and_the_record(tmp_path, run_specs):
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=2, out=tmp_path, simplified_reps=2,
                             figures=False, progress=False, planner_settings=["replan.hg_time=arrival"])
    # the click budget is off in the paper's comparison (optimization to convergence) ...
    want = ("request_budget_ms=0", "replan.hg_time=arrival")
    assert [s.planner_settings for s in run_specs] == [want] * 4 and len(data["errors"]) == 4
    assert data["meta"]["planner_settings"] == list(want)
    assert data["simplified"]["htp"]["ok"] == 2
    assert "Planner variant: `request_budget_ms=0`, `replan.hg_time=arrival`" in (tmp_path / "bench.md").read_text()
    # ... unless the variant sets one
    run_specs.clear()
    bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "b", simplified_reps=0,
                      figures=False, progress=False, planner_settings=["request_budget_ms=15"])
    assert [s.planner_settings for s in run_specs] == [("request_budget_ms=15",)] * 2


def test_the_sim_variant_reaches_every_run_and_the_record(tmp_path, run_specs):
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=2, out=tmp_path, simplified_reps=0,
                             figures=False, progress=False, sim_settings=["fpv_uptilt_deg=0"])
    assert [s.sim_settings for s in run_specs] == [("fpv_uptilt_deg=0",)] * 4
    assert data["meta"]["sim_settings"] == ["fpv_uptilt_deg=0"]
    assert "Simulator variant: `fpv_uptilt_deg=0`" in (tmp_path / "bench.md").read_text()
    run_specs.clear()
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "p", simplified_reps=0,
                             figures=False, progress=False, pilot_settings=["pixel_noise_px=6"],
                             operator_settings=["guidance.t_pred=1.5"])
    assert [s.pilot_settings for s in run_specs] == [("pixel_noise_px=6",)] * 2
    assert data["meta"]["operator_settings"] == ["guidance.t_pred=1.5"]
    assert "Pilot variant: `pixel_noise_px=6`" in (tmp_path / "p" / "bench.md").read_text()
    with pytest.raises(ValueError, match="PilotConfig"):
        bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "q",
                          pilot_settings=["pixel_noise_px=-1"], progress=False)


def test_sim_operator_and_pilot_variants_are_passed_to_each_lockstep_and_process_run(tmp_path, monkeypatch):
    import deploy.lockstep as lockstep

    seen = {}

    def fake_lockstep(scenario, mode, pilot, total_time, seed, config, session_path=None):
        seen["lockstep"] = (config.sim_settings, config.operator_settings, config.pilot_settings)
        seen["session_path"] = session_path
        raise RuntimeError("stop here")

    def fake_subprocess(cmd, **kwargs):
        seen["processes"] = cmd
        raise RuntimeError("stop here")

    monkeypatch.setattr(lockstep, "run_lockstep", fake_lockstep)
    monkeypatch.setattr(bench_paper.subprocess, "run", fake_subprocess)
    for processes in (False, True):
        with pytest.raises(RuntimeError, match="stop here"):
            bench_paper.run_one(bench_paper.RunSpec("htp", 10.0, 0, processes, sim_settings=("fpv_uptilt_deg=5",),
                                                    operator_settings=("guidance.t_pred=1.5",),
                                                    pilot_settings=("pixel_noise_px=6",)),
                                "short_course_changed", tmp_path)
    assert seen["lockstep"] == (("fpv_uptilt_deg=5",), ("guidance.t_pred=1.5",), ("pixel_noise_px=6",))
    for flag, item in (("--sim-set", "fpv_uptilt_deg=5"), ("--operator-set", "guidance.t_pred=1.5"),
                       ("--pilot-set", "pixel_noise_px=6")):
        assert seen["processes"][seen["processes"].index(flag) + 1] == item
    assert seen["session_path"] is None and "--record" not in seen["processes"]
    # --sessions: each run records its session beside its report
    for processes in (False, True):
        with pytest.raises(RuntimeError, match="stop here"):
            bench_paper.run_one(bench_paper.RunSpec("htp", 10.0, 3, processes, session=True),
                                "short_course_changed", tmp_path)
    assert seen["session_path"] == tmp_path / "htp_T10_s3.mcap"
    assert seen["processes"][seen["processes"].index("--record") + 1] == str(tmp_path / "htp_T10_s3.mcap")


def test_a_bench_with_sessions_leaves_one_htp_explain_reads_beside_each_report(tmp_path, capsys):
    from services.cli import main

    bench_paper.bench("short_course_changed", totals=[10.0], runs=1, modes=("htp",), out=tmp_path, simplified_reps=0,
                      figures=False, progress=False, opt_delay_s=0.004, sessions=True)
    session = tmp_path / "reports" / "htp_T10_s0.mcap"
    assert session.exists() and (tmp_path / "reports" / "htp_T10_s0.json").exists()
    assert main(["explain", str(session)]) == 0
    report = json.loads((tmp_path / "reports" / "htp_T10_s0.json").read_text())
    out = capsys.readouterr().out
    assert ("no collision" in out) == (report["collisions"] == 0)


def test_a_fixed_optimizer_delay_reaches_every_lockstep_run_and_the_record(tmp_path, run_specs):
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=2, out=tmp_path, simplified_reps=0,
                             figures=False, progress=False, opt_delay_s=0.004)
    assert [s.opt_delay_s for s in run_specs] == [0.004] * 4 and data["meta"]["opt_delay_s"] == 0.004
    assert "Optimizer delay (lockstep): fixed 4 ms" in (tmp_path / "bench.md").read_text()
    run_specs.clear()
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "m", simplified_reps=0,
                             figures=False, progress=False)
    assert [s.opt_delay_s for s in run_specs] == [None] * 2 and data["meta"]["opt_delay_s"] is None
    assert "Optimizer delay" not in (tmp_path / "m" / "bench.md").read_text()
    for bad, kw in ((-0.001, {}), (math.nan, {}), (0.004, {"processes": True})):
        with pytest.raises(ValueError, match="opt_delay_s"):
            bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "x", progress=False,
                              opt_delay_s=bad, **kw)


def test_the_opt_delay_option_is_in_ms(tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(bench_paper, "bench", lambda *a, **kw: seen.update(kw) or {"errors": []})
    parser = argparse.ArgumentParser()
    bench_paper.add_arguments(parser)
    (tmp_path / "bench.md").write_text("table\n")
    args = parser.parse_args(["--out", str(tmp_path), "--opt-delay", "4", "--no-figures"])
    bench_paper.run(args)
    assert seen["opt_delay_s"] == pytest.approx(0.004)
    # a bad delay is a usage error, before anything flies
    seen.clear()
    for argv, match in ((["--opt-delay", "-1"], "--opt-delay must be"), (["--map-delay", "nan"], "--map-delay must be"),
                        (["--opt-delay", "4", "--processes"], "--opt-delay is for lockstep")):
        with pytest.raises(SystemExit, match=match):
            bench_paper.run(parser.parse_args(["--out", str(tmp_path), *argv]))
    assert seen == {}


def test_a_map_delay_reaches_every_lockstep_run_and_the_record(tmp_path, run_specs):
    data = bench_paper.bench("short_course_changed", totals=[10.0], runs=2, out=tmp_path, simplified_reps=0,
                             figures=False, progress=False, map_delay_s=0.1)
    assert [s.map_delay_s for s in run_specs] == [0.1] * 4 and data["meta"]["map_delay_s"] == 0.1
    assert "Map delay (lockstep): 0.1 s" in (tmp_path / "bench.md").read_text()
    for bad, kw in ((-0.1, {}), (0.1, {"processes": True})):
        with pytest.raises(ValueError, match="map_delay_s"):
            bench_paper.bench("short_course_changed", totals=[10.0], runs=1, out=tmp_path / "x", progress=False,
                              map_delay_s=bad, **kw)
