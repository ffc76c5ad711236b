"""Mapper configuration: defaults, TOML file, command-line flags, validation."""
import argparse

import pytest

from services.mapper.config import MapperConfig, add_config_arguments, config_from_args, load_config


def parse(argv):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_follow_the_paper():
    c = MapperConfig()
    assert (c.resolution, c.d_max, c.range_max, c.world_max) == (0.05, 0.6, 2.5, (55.0, 40.0, 5.0))


def test_file_then_flags(tmp_path):
    path = tmp_path / "mapper.toml"
    path.write_text("[mapper]\nresolution = 0.1\nd_max = 1.5\ntile_size = 16\nworld_max = [10.0, 10.0, 3.0]\n")
    c = load_config(path)
    assert (c.resolution, c.d_max, c.tile_size, c.world_max) == (0.1, 1.5, 16, (10.0, 10.0, 3.0))
    args = parse(["--config", str(path), "--d-max", "1.2", "--range-max", "3", "--world-size", "20", "20", "4"])
    c = config_from_args(args)
    assert (c.resolution, c.d_max, c.range_max, c.world_max) == (0.1, 1.2, 3.0, (20.0, 20.0, 4.0))
    assert config_from_args(parse([])) == MapperConfig()


def test_top_level_keys_are_accepted(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text("range_max = 2.0\n")
    assert load_config(path).range_max == 2.0


@pytest.mark.parametrize(
    "text, match",
    [
        ("[mapper]\nresoluton = 0.1\n", "unknown"),
        ("[mapper]\nd_max = 0.5\n", "2 x safety_epsilon"),
        ("[mapper]\nresolution = -1\n", "resolution"),
        ("[mapper]\ntile_size = 2.5\n", "tile_size"),
        ("[mapper]\nedt_method = 'fast'\n", "edt_method"),
        ("[mapper]\nworld_max = [1, 2]\n", "world_max"),
        ("not toml = = 1", "TOML"),
    ],
)
def test_bad_files_name_the_problem(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(path)


def test_bad_flags_are_errors():
    with pytest.raises(ValueError, match="d_max"):
        config_from_args(parse(["--d-max", "0.3"]))
    with pytest.raises(ValueError, match="cannot read"):
        load_config("/nonexistent/mapper.toml")
