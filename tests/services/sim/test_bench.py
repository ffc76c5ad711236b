import argparse

from services.sim import bench


def test_bench_runs_and_counts_every_part(capsys):
    result = bench.measure("short_course", seconds=0.5, total_time=10.0, fpv_size=(64, 48), depth_size=(32, 24))
    parts = result["parts"]
    assert len(parts["physics"].cpu) == 100                    # 0.5 s at 200 Hz
    assert len(parts["depth"].cpu) == 10 and len(parts["fpv"].cpu) == 8 and len(parts["encode"].cpu) == 8
    table = bench.format_table(result)
    assert "physics step" in table and "real-time factor" in table

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--scenario", "short_course", "--seconds", "0.2", "--fpv-size", "32x24",
                              "--depth-size", "16x12", "--fpv-mode", "exact", "--encode", "png"])
    assert bench.run(args) == 0
    assert "fpv 32x24 render (exact)" in capsys.readouterr().out
