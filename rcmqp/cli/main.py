"""Command line: ``rcmqp run spiral --alpha 0.5 --out DIR`` and friends."""

from __future__ import annotations

import argparse
import importlib
import json
import signal
import sys
import time
from pathlib import Path

from rcmqp.cli.config import config_arguments, write_config
from rcmqp.cli.types import Parser, output_dir, text
from rcmqp.exceptions import RcmqpError
from rcmqp.extras import missing, require
from rcmqp.io import prepare_out, write_json
from rcmqp.provenance import run_info, version

COMMANDS = {
    "run": ("rcmqp.cli.experiments", ("sim",)),
    "table": ("rcmqp.cli.experiments", ("sim",)),
    "compare": ("rcmqp.cli.experiments", ("sim",)),
    "robot": ("rcmqp.cli.robot", ()),  # its dry run names the sim extra itself
    "report": ("rcmqp.cli.report", ("sim",)),
    "bench": ("rcmqp.cli.bench", ("sim",)),
    "qp-export": ("rcmqp.cli.bench", ("sim",)),
    "tune": ("rcmqp.cli.tune", ("sim", "tune")),
    "robustness": ("rcmqp.cli.robustness", ("sim",)),
}
"""Command -> the module of its ``add_<command>_command`` (imported only to register it) and the extras it needs
(docs/index.md)."""

SAFETY_STOP_EXIT = 3
"""Exit code of a command whose run (or one of whose runs) the safety layer stopped."""


def stop_exit_code(runs: dict[str, dict]) -> int:
    """0, or :data:`SAFETY_STOP_EXIT` after printing each stopped run's reason (metrics per run name)."""
    stopped = {name: m for name, m in runs.items() if m.get("stop_reason")}
    for name, m in stopped.items():
        print(f"rcmqp: safety stop in {name} at step {m['stop_step']}: {m['stop_reason']}", file=sys.stderr)
    return SAFETY_STOP_EXIT if stopped else 0


def build_parser() -> argparse.ArgumentParser:
    """The commands whose extras are installed; the others are listed with the extras they need."""
    absent = {name: missing(*extras) for name, (_, extras) in COMMANDS.items()}
    unavailable = ", ".join(f"{name} ({'+'.join(extras)})" for name, extras in absent.items() if extras)
    parser = Parser(prog="rcmqp", description=__doc__,
                    epilog=f"needing an extra not installed: {unavailable}" if unavailable else None)
    parser.add_argument("--version", action="version", version=f"rcmqp {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, _) in COMMANDS.items():
        if not absent[name]:
            getattr(importlib.import_module(module), f"add_{name.replace('-', '_')}_command")(sub)
    for command in sub.choices.values():
        command.add_argument("--config", type=text, metavar="FILE.toml", default=None,
                             help="read the settings from a config.toml (as each run writes); options given here win")
    return parser


def _split_config(argv: list[str]) -> tuple[str | None, list[str]]:
    """The FILE of ``--config FILE`` in ``argv`` (None: not given) and the other words."""
    for i, token in enumerate(argv):
        if token == "--config" or token.startswith("--config="):
            path = token.partition("=")[2] if "=" in token else (argv[i + 1] if i + 1 < len(argv) else "")
            return path, argv[:i] + argv[i + (1 if "=" in token else 2):]
    return None, argv


def _commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _with_config(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``argv`` with the settings of its ``--config FILE`` put before its own options."""
    config, rest = _split_config(argv)
    if not config or not rest or rest[0] not in _commands(parser):
        return argv  # argparse names the error
    return [rest[0], *config_arguments(config, _commands(parser)[rest[0]], rest[1:]), *rest[1:]]


def _write_settings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The command's output folder made (checked writable before any work) with ``config.toml`` in it, unless the
    command sets ``replayable=False``."""
    command = _commands(parser)[args.command]
    out = next((a for a in command._actions if a.dest == "out"), None)
    if out is not None and out.type is output_dir and args.out is not None:
        folder = prepare_out(args.out)
        if getattr(args, "replayable", True):
            write_config(folder / "config.toml", command, args)


def main(argv: list[str] | None = None) -> int:
    given, args, started = list(sys.argv[1:] if argv is None else argv), None, time.time()
    try:
        command = next((word for word in _split_config(given)[1] if not word.startswith("-")), None)
        if command in COMMANDS:
            require(f"rcmqp {command}", *COMMANDS[command][1])
        parser = build_parser()
        args = parser.parse_args(_with_config(parser, given))
        _write_settings(parser, args)
        return args.func(args)
    except SystemExit as stop:  # argparse printed the usage error (exit 2) or the help (exit 0)
        return stop.code
    except RcmqpError as err:
        print(f"rcmqp: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # what ran is written (the interrupted run as far as it went)
        print("rcmqp: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    finally:
        if args is not None:
            _stamp_metrics(args, started, ["rcmqp", *given])


STAMPED = ("metrics.json", "robustness.json", "best_gains.json", "gain_schedule.json")
"""The results that get the ``run`` section (a summary of several runs has it in each run's metrics.json)."""


def _stamp_metrics(args: argparse.Namespace, since: float, command: list[str]) -> None:
    """Add the ``run`` section to every :data:`STAMPED` file the command wrote under its output folder."""
    out = getattr(args, "out", None)
    if out is None or not Path(out).is_dir():
        return
    from rcmqp.cli.options import budget_from

    bound = ("closed form: no iterative solver" if getattr(args, "backend", None) != "qp"
             else budget_from(args, robot=args.command == "robot").describe())  # how the QP stages were bounded
    if args.command == "report":  # it runs no controller: the log's metrics name the one that ran
        bound = None
    info = run_info(command, getattr(args, "solver", None), bound)
    for path in (path for name in STAMPED for path in Path(out).rglob(name)):
        if path.stat().st_mtime >= since - 1.0:
            metrics = json.loads(path.read_text())
            if isinstance(metrics, dict):
                write_json(path, {"run": info, **{k: v for k, v in metrics.items() if k != "run"}})


if __name__ == "__main__":
    sys.exit(main())
