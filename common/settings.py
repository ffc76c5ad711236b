"""``FIELD=VALUE`` overrides of frozen config dataclasses, from the command line.

Every service and bench that takes ``--set`` / ``--planner-set`` / ``--sim-set`` parses
them here, so a researcher can fly or bench a planner variant without editing code
(``htp bench paper --planner-set replan.hg_time=arrival``) and every tool spells and
checks them the same way.

* ``FIELD`` names a field of the config; a dotted name reaches into a nested config
  dataclass (``replan.box`` is ``PlannerConfig.replan.box``).
* ``VALUE`` is read as the type of the field's current value: ``true``/``false`` (also
  1/0, yes/no) for booleans, integers, floats, enum values, comma-separated numbers for
  tuples, text for strings; a field whose default is None takes a Python literal.
* Anything else -- an unknown field, a value that does not parse, one the config's own
  validation refuses -- raises ``ValueError`` naming the setting; nothing is half applied.
"""
from __future__ import annotations

import ast
import dataclasses
import enum
from typing import Iterable, TypeVar

T = TypeVar("T")

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def parse_assignment(item: str) -> tuple[str, str]:
    """``"a.b=3"`` -> ``("a.b", "3")``; ValueError without a ``=`` or a name."""
    name, sep, raw = str(item).partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"setting {item!r}: expected FIELD=VALUE")
    return name, raw.strip()


def _convert(current, raw: str, label: str, annotation: str = ""):
    if isinstance(current, bool):
        low = raw.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ValueError(f"{label}: expected true or false, got {raw!r}")
    if isinstance(current, enum.Enum):
        try:
            return type(current)(raw)
        except ValueError:
            choices = ", ".join(str(m.value) for m in type(current))
            raise ValueError(f"{label}: expected one of {choices}, got {raw!r}") from None
    if isinstance(current, int):
        if "float" in str(annotation):   # a float field written with an integer default (x: float = 1)
            current = float(current)
        else:
            try:
                return int(raw)
            except ValueError:
                raise ValueError(f"{label}: expected an integer, got {raw!r}") from None
    if isinstance(current, float):
        try:
            return float(raw)
        except ValueError:
            raise ValueError(f"{label}: expected a number, got {raw!r}") from None
    if isinstance(current, tuple):
        try:
            return tuple(float(x) for x in raw.split(",")) if raw else ()
        except ValueError:
            raise ValueError(f"{label}: expected numbers separated by commas, got {raw!r}") from None
    if isinstance(current, str):
        return raw
    if current is None:
        try:
            return ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return raw
    raise ValueError(f"{label}: a {type(current).__name__} cannot be set from the command line")


def _apply(config, path: list[str], raw: str, label: str):
    if not dataclasses.is_dataclass(config):
        raise ValueError(f"{label}: {'.'.join(path)} is not inside a config")
    fields = {f.name: f for f in dataclasses.fields(config)}
    names = list(fields)
    head = path[0]
    if head not in names:
        raise ValueError(f"{label}: {type(config).__name__} has no field {head!r} (fields: {', '.join(names)})")
    current = getattr(config, head)
    if len(path) > 1:
        value = _apply(current, path[1:], raw, label)
    elif dataclasses.is_dataclass(current):
        sub = ", ".join(f.name for f in dataclasses.fields(current))
        raise ValueError(f"{label}: {head} is a group of settings; name one of them as {head}.FIELD ({sub})")
    else:
        value = _convert(current, raw, label, fields[head].type)
    try:
        return dataclasses.replace(config, **{head: value})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{label}: {exc}") from None


def apply_settings(config: T, items: Iterable[str] | None) -> T:
    """``config`` with every ``FIELD=VALUE`` of ``items`` applied in order (see the module
    docstring); ValueError naming the first bad one."""
    for item in items or ():
        name, raw = parse_assignment(item)
        config = _apply(config, name.split("."), raw, f"setting {item!r}")
    return config


# The variant flags of htp fly and the benches: flag -> (the config it overrides, an example).
VARIANT_FLAGS = {
    "--planner-set": ("PlannerConfig (dotted for nested fields)", "replan.hg_time=arrival"),
    "--sim-set": ("SimConfig", "fpv_uptilt_deg=15"),
    "--operator-set": ("OperatorConfig (dotted for nested fields)", "guidance.t_pred=1.5"),
    "--pilot-set": ("the synthetic pilot's PilotConfig", "pixel_noise_px=6"),
}


def add_variant_arguments(parser, flags=tuple(VARIANT_FLAGS)) -> None:
    """Add the repeatable ``FIELD=VALUE`` override ``flags`` (of VARIANT_FLAGS) to an argparse
    parser; each collects into a list (``--planner-set`` -> ``args.planner_set``)."""
    for flag in flags:
        config, example = VARIANT_FLAGS[flag]
        parser.add_argument(flag, action="append", default=[], metavar="FIELD=VALUE",
                            help=f"override a field of {config} for the flight(s) (repeatable), "
                                 f"e.g. {flag} {example}")
