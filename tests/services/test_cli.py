"""The `htp` command: every subcommand has --help and loads its module."""
import argparse
import importlib

import pytest

from services import cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: htp {name}")


def _undocumented(parser: argparse.ArgumentParser, path: str) -> list[str]:
    """The options and arguments of ``parser`` and its subcommands that have no help text."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _undocumented(sub, f"{path} {name}")
        elif action.help is None and action.dest != "help":
            out.append(f"{path} {action.option_strings[0] if action.option_strings else action.dest}")
    return out


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_option_of_every_subcommand_says_what_it_does(name):
    parser = argparse.ArgumentParser(prog=f"htp {name}")
    importlib.import_module(cli.COMMANDS[name][0]).add_arguments(parser)
    assert _undocumented(parser, f"htp {name}") == []


def test_no_command_prints_usage_and_fails(capsys):
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_unknown_command_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["teleport"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
