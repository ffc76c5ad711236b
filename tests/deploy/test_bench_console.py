"""`htp bench console` is registered and takes the console bench's own options."""
from __future__ import annotations

import argparse

from deploy import bench


def test_bench_console_is_registered_with_its_options():
    assert bench.BENCHES["console"][0] == "services.operator.console.bench"
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["console", "--fps", "15", "0", "--seconds", "2", "--size", "320x240"])
    assert getattr(args, "_bench_error", None) is None
    assert args._bench_module == "services.operator.console.bench"
    assert (args.fps, args.seconds, args.size) == ([15.0, 0.0], 2.0, "320x240")


def test_a_bad_size_is_refused_without_a_browser(capsys):
    from services.operator.console import bench as console_bench

    assert console_bench.run(argparse.Namespace(fps=[15.0], seconds=1.0, size="big")) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().out
