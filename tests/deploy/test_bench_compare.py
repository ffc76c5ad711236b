"""htp bench compare: flights paired by (mode, T, seed), discordant pairs, exact McNemar p."""
import json

import pytest

from deploy.bench_compare import compare, failure_tags, load_flights, mcnemar_p, wilson


def _report(mode="htp", T=25.0, seed=0, collided=False, gates=10, events=()):
    return {"mode": mode, "total_time_s": T, "seed": seed, "collided": collided, "collisions": int(collided),
            "gates_passed": gates, "gates_total": 10, "all_gates": gates == 10, "events": list(events)}


HIT_POLE = {"kind": "collision", "t": 6.7, "detail": "hit obstacle0:cylinder (clearance 0.187 m < radius 0.2 m)"}
MISSED_9 = {"kind": "gate_missed", "t": 21.1, "gate": 8,
            "detail": "gate9 missed: crossed its plane outside the opening at (+1.49, -0.51) m from its centre"}


def _side(tmp_path, name, reports, nested=True):
    folder = tmp_path / name / ("reports" if nested else "")
    folder.mkdir(parents=True, exist_ok=True)
    for r in reports:
        (folder / f"{r['mode']}_T{r['total_time_s']:g}_s{r['seed']}.json").write_text(json.dumps(r))
    return tmp_path / name


def test_wilson_interval_and_exact_mcnemar_p():
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson(0, 10)[0] == 0.0 and wilson(0, 10)[1] == pytest.approx(0.2775, abs=1e-3)
    assert wilson(10, 10)[1] == pytest.approx(1.0) and wilson(10, 10)[0] == pytest.approx(1 - wilson(0, 10)[1])
    assert mcnemar_p(0, 0) == 1.0 and mcnemar_p(3, 3) == 1.0
    assert mcnemar_p(6, 0) == pytest.approx(2 * 0.5 ** 6) == mcnemar_p(0, 6)
    assert mcnemar_p(15, 9) > 0.05 > mcnemar_p(22, 7)


def test_failure_tags_name_what_was_hit_and_which_gate_was_missed():
    r = _report(collided=True, gates=9, events=[{"kind": "gate_passed", "detail": "gate1 passed"}, HIT_POLE,
                                                  MISSED_9, {"kind": "collision", "detail": "hit gate6"}, "junk"])
    assert failure_tags(r) == ["hit obstacle0", "gate9 missed", "hit gate6"]
    assert failure_tags({"events": None}) == []


def test_flights_pair_by_mode_speed_and_seed_and_the_discordant_pairs_are_counted(tmp_path):
    a = [_report(seed=s, collided=s in (1, 2)) for s in range(6)] + [_report(T=35.0, seed=s) for s in range(3)]
    b = [_report(seed=s, gates=9 if s == 3 else 10, events=[MISSED_9] if s == 3 else [])
         for s in range(6)] + [_report(T=35.0, seed=s) for s in range(4)]
    rows = compare(load_flights([_side(tmp_path, "a", a)]), load_flights([_side(tmp_path, "b", b, nested=False)]))
    by = {(r["mode"], r["total_time_s"]): r for r in rows}
    fast, slow, pooled = by["htp", 25.0], by["htp", 35.0], by["htp", None]
    assert (fast["runs"], fast["ok_a"], fast["ok_b"], fast["only_a"], fast["only_b"]) == (6, 4, 5, 1, 2)
    assert fast["p"] == pytest.approx(1.0) and fast["seeds"] == list(range(6))
    assert fast["failures_b"] == {"gate9 missed": 1} and not fast["failures_a"]
    assert slow["runs"] == 3 and slow["ok_a"] == slow["ok_b"] == 3       # seed 3 of T = 35 is on one side only
    assert pooled["runs"] == 9 and pooled["ok_a"] == 7 and pooled["ok_b"] == 8
    # by collision alone side B's extra failure (a missed gate) does not count
    cf = {r["total_time_s"]: r for r in compare(load_flights([tmp_path / "a"]), load_flights([tmp_path / "b"]),
                                                "collision_free")}
    assert (cf[25.0]["ok_a"], cf[25.0]["ok_b"], cf[25.0]["only_b"]) == (4, 6, 2)
    with pytest.raises(ValueError, match="metric"):
        compare({}, {}, "fastest")


def test_a_side_of_several_benches_skips_what_is_not_a_report_and_a_flight_read_twice(tmp_path):
    first = _side(tmp_path, "s0", [_report(seed=0), _report(seed=1, collided=True)])
    second = _side(tmp_path, "s1", [_report(seed=1), _report(seed=2)])
    (second / "reports" / "broken.json").write_text("{not json")
    (second / "reports" / "other.json").write_text(json.dumps({"rows": []}))
    warnings = []
    flights = load_flights([first, second], warnings.append)
    assert sorted(k[2] for k in flights) == [0, 1, 2]
    assert flights["htp", 25.0, 1]["clean"] is False           # the first report of seed 1 is kept
    assert len(warnings) == 3 and sum("not a flight report" in w for w in warnings) == 2
    with pytest.raises(ValueError, match="no such directory"):
        load_flights([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no flight reports"):
        load_flights([tmp_path / "empty"])


def test_htp_bench_compare_prints_the_tables_and_refuses_sides_it_cannot_pair(tmp_path, capsys):
    from services.cli import main

    a = _side(tmp_path, "a", [_report(seed=s, collided=s < 6, events=[HIT_POLE] if s < 6 else []) for s in range(8)])
    b = _side(tmp_path, "b", [_report(seed=s) for s in range(8)])
    out = tmp_path / "cmp" / "compare.json"
    assert main(["bench", "compare", "--a", str(a), "--b", str(b), "--names", "old", "new", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| old ok | new ok |" in text and "| htp | 25 | 0-7 | 2 / 8 (" in text and "| 0 | 6 | 0.03 |" in text
    assert "| htp | 25 | hit obstacle0 | 6 | 0 |" in text
    saved = json.loads(out.read_text())
    assert saved["metric"] == "clean" and saved["rows"][0]["only_b"] == 6
    other = _side(tmp_path, "c", [_report(mode="non_hg", seed=0)])
    assert main(["bench", "compare", "--a", str(a), "--b", str(other)]) == 2
    assert "share no flight" in capsys.readouterr().err
    assert main(["bench", "compare", "--a", str(tmp_path / "missing"), "--b", str(b)]) == 2
    assert "no such directory" in capsys.readouterr().err
