"""Settings files: a command's resolved options written as ``config.toml`` beside its results, and read back
with ``--config FILE`` (one key per option; options given on the command line win)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import tomllib

from rcmqp.exceptions import InvalidInputError
from rcmqp.io import write_text

NOT_SETTINGS = {"help", "version", "config", "out", "func", "command"}
"""Option destinations that are not settings of a run (where it writes is given anew)."""


def settings(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The command's options that a settings file holds, by key (the option's name with underscores)."""
    return {a.dest: a for a in parser._actions if a.dest not in NOT_SETTINGS and a.dest != argparse.SUPPRESS}


def write_config(path: str | Path, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``args``' settings as TOML (options left at None are left out): a JSON boolean, number, string or array is
    one (other objects: their string)."""
    lines = [f"# rcmqp {args.command}: rerun with `rcmqp {args.command} --config {Path(path).name} --out DIR`"]
    for key in settings(parser):
        value = getattr(args, key, None)
        if value is not None:
            plain = isinstance(value, bool | int | float | str | list | tuple)
            lines.append(f"{key} = {json.dumps(value if plain else str(value))}")
    write_text(path, "\n".join(lines) + "\n")


def _argv_value(value) -> str:
    if isinstance(value, list):
        return ",".join(_argv_value(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


def config_arguments(path: str, parser: argparse.ArgumentParser, given: list[str]) -> list[str]:
    """The settings of the TOML file ``path`` as command-line arguments for ``parser``, to be put before the
    ``given`` ones (which then win); positionals only where ``given`` has none."""
    try:
        values = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InvalidInputError(f"--config: no such file {path!r}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise InvalidInputError(f"--config {path}: not a readable TOML file ({err})") from None
    known = settings(parser)
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise InvalidInputError(f"--config {path}: unknown key(s) {unknown}; the keys are {', '.join(known)}")
    options, positionals = [], []
    has_positional = bool(given) and not given[0].startswith("-")
    for key, value in values.items():
        action = known[key]
        if not action.option_strings:
            if not has_positional:
                positionals.append(_argv_value(value))
        elif isinstance(action, argparse._StoreTrueAction):
            if not isinstance(value, bool):
                raise InvalidInputError(f"--config {path}: {key} must be true or false, got {value!r}")
            options += [action.option_strings[-1]] if value else []
        else:
            options += [action.option_strings[-1], _argv_value(value)]
    return positionals + options
