"""Command line: ``rcmqp run spiral --alpha 0.5 --out DIR`` and friends."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from rcmqp.cli.config import config_arguments, write_config
from rcmqp.cli.status import stop_exit_code
from rcmqp.cli.types import Parser, names, number, output_dir
from rcmqp.exceptions import RcmqpError
from rcmqp.extras import missing, require
from rcmqp.io import prepare_out, write_json, write_text
from rcmqp.provenance import run_info, version
from rcmqp.solvers.registry import CONTROLLERS


def _cmd_compare(args: argparse.Namespace) -> int:
    from rcmqp.app.compare import compare
    from rcmqp.cli.options import scenario_from

    scenario = scenario_from(args)
    prepare_out(args.out)
    results = compare(scenario, args.controllers, args.out, not args.no_progress)
    print((Path(args.out) / "comparison.md").read_text())
    return stop_exit_code(results) if results else 1


BENCH_MAX_STEPS = 18000
"""Most replayed states per set of ``rcmqp bench``: the 20 s spiral from t = 2 s."""


def _cmd_bench(args: argparse.Namespace) -> int:
    from rcmqp.bench.suite import BenchSettings, markdown, run_benchmarks

    settings = BenchSettings.quick() if args.quick else BenchSettings()
    given = {k: getattr(args, k) for k in ("steps", "passes", "arms") if getattr(args, k) is not None}
    result = run_benchmarks(replace(settings, **given, progress=not args.no_progress))
    out, text = prepare_out(args.out), markdown(result)
    write_json(out / "bench.json", result)
    write_text(out / "bench.md", text)
    print(text)
    print(f"wrote {out / 'bench.json'} and {out / 'bench.md'} in {result['wall_time_s']:.0f} s")
    return 0


def add_bench_command(sub) -> None:
    """``rcmqp bench --out DIR [--quick]``: the whole control step per backend, the closed loop, scaling with arms."""
    p = sub.add_parser("bench", help="time the whole control step per backend as ratios to T0, the closed loop and "
                                     "scaling with arms (solver against solver: qp-export)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory for bench.json and bench.md")
    p.add_argument("--quick", action="store_true",
                   help="short run (~1 min): 800 states per set, 2 replays, scaling to 2 arms on 400 states")
    p.add_argument("--steps", type=number(100, BENCH_MAX_STEPS, integer=True), default=None,
                   help=f"replayed states per set, in [100, {BENCH_MAX_STEPS}] (default 4000; the 2 s sets have 2000)")
    p.add_argument("--passes", type=number(1, 10, integer=True), default=None,
                   help="replays of each backend, in [1, 10] (default 3)")
    p.add_argument("--arms", type=number(1, 4, integer=True), default=None,
                   help="scaling up to this many arms, in [1, 4] (default 3)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=_cmd_bench)


def _cmd_qp_export(args: argparse.Namespace) -> int:
    from rcmqp.bench.qp_export import MODULE, export

    for name, count in export(args.out, args.count, args.seed, tuple(args.families)).items():
        print(f"{name}: {count} QPs")
    print(f"test set in {args.out}; run it with: python {Path(args.out) / (MODULE + '.py')} run")
    return 0


def add_qp_export_command(sub) -> None:
    """``rcmqp qp-export --out DIR``: the controller's QPs as a qpbenchmark test set."""
    from rcmqp.bench.qp_export import FAMILIES as families

    p = sub.add_parser("qp-export", help="write the controller's QPs as a qpbenchmark test set")
    p.add_argument("--out", type=output_dir, required=True, help="folder of the test set")
    p.add_argument("--count", type=number(1, 1000, integer=True), default=25, help="QPs per family, in [1, 1000]")
    p.add_argument("--families", type=names(families), default=(),
                   help=f"comma-separated subset of {', '.join(families)} (default all)")
    p.add_argument("--seed", type=number(0, 2**31, integer=True), default=0, help="seed of the random states")
    p.set_defaults(func=_cmd_qp_export)


def add_run_command(sub) -> None:
    """``rcmqp run NAME --out DIR``: an experiment of the registry."""
    from rcmqp.app.experiments import EXPERIMENTS
    from rcmqp.cli.experiments import add_experiment_options, cmd_experiment
    from rcmqp.cli.options import add_controller_options, add_scenario_options, add_watch_options
    from rcmqp.cli.platform import add_platform_options

    run = sub.add_parser("run", help="run a scenario in MuJoCo and write metrics, log and plots")
    run.add_argument("scenario", choices=[n for n in EXPERIMENTS if n != "table"], help="experiment name")
    run.add_argument("--out", type=output_dir, required=True, help="output directory")
    add_scenario_options(run)
    add_controller_options(run)
    add_experiment_options(run)
    add_platform_options(run)
    add_watch_options(run)
    run.set_defaults(func=cmd_experiment)


def add_table_command(sub) -> None:
    from rcmqp.cli import experiments
    from rcmqp.cli.options import add_scenario_options

    experiments.add_table_command(sub, add_scenario_options)


def add_compare_command(sub) -> None:
    from rcmqp.cli.options import add_scenario_options

    cmp = sub.add_parser("compare", help="run several controllers on one scenario and compare them")
    cmp.add_argument("scenario", choices=["spiral"], help="scenario name")
    cmp.add_argument("--controllers", type=names(CONTROLLERS), default=["P", "Z", "UK"],
                     help="comma-separated, from " + ", ".join(CONTROLLERS))
    cmp.add_argument("--out", type=output_dir, required=True, help="output directory")
    add_scenario_options(cmp)
    cmp.set_defaults(func=_cmd_compare)


def _from(module: str):
    """The ``add_<command>_command`` of ``module``, imported when called."""
    return lambda sub: getattr(importlib.import_module(module), f"add_{module.rpartition('.')[2]}_command")(sub)


COMMANDS = {
    "run": (add_run_command, ("sim",)),
    "table": (add_table_command, ("sim",)),
    "compare": (add_compare_command, ("sim",)),
    "robot": (_from("rcmqp.cli.robot"), ()),  # its dry run names the sim extra itself
    "report": (_from("rcmqp.cli.report"), ("sim",)),
    "bench": (add_bench_command, ("sim",)),
    "qp-export": (add_qp_export_command, ("sim",)),
    "tune": (_from("rcmqp.cli.tune"), ("sim", "tune")),
    "robustness": (_from("rcmqp.cli.robustness"), ("sim",)),
}
"""Command -> its registration (which imports its modules) and the extras it needs (docs/index.md)."""


def build_parser() -> argparse.ArgumentParser:
    """The commands whose extras are installed; the others are listed with the extras they need."""
    absent = {name: missing(*extras) for name, (_, extras) in COMMANDS.items()}
    unavailable = ", ".join(f"{name} ({'+'.join(extras)})" for name, extras in absent.items() if extras)
    parser = Parser(prog="rcmqp", description=__doc__,
                    epilog=f"needing an extra not installed: {unavailable}" if unavailable else None)
    parser.add_argument("--version", action="version", version=f"rcmqp {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (register, _) in COMMANDS.items():
        if not absent[name]:
            register(sub)
    for command in sub.choices.values():
        command.add_argument("--config", metavar="FILE.toml", default=None,
                             help="read the settings from a config.toml (as each run writes); options given here win")
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The command named in ``argv`` (the first word that is not an option or the value of --config)."""
    words = iter(argv)
    for word in words:
        if word == "--config":
            next(words, None)
        elif not word.startswith("-"):
            return word
    return None


def _commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _with_config(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``argv`` with the settings of its ``--config FILE`` put before its own options."""
    for i, token in enumerate(argv):
        if token == "--config" or token.startswith("--config="):
            path = token.partition("=")[2] if "=" in token else (argv[i + 1] if i + 1 < len(argv) else "")
            rest = argv[:i] + argv[i + (1 if "=" in token else 2):]
            if not path or not rest or rest[0] not in _commands(parser):
                return argv  # argparse names the error
            return [rest[0], *config_arguments(path, _commands(parser)[rest[0]], rest[1:]), *rest[1:]]
    return argv


def _write_settings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``config.toml`` in the command's output folder, if it writes one."""
    command = _commands(parser)[args.command]
    out = next((a for a in command._actions if a.dest == "out"), None)
    if out is not None and out.type is output_dir and args.out is not None:
        write_config(prepare_out(args.out) / "config.toml", command, args)


def main(argv: list[str] | None = None) -> int:
    given = list(sys.argv[1:] if argv is None else argv)
    try:
        command = _command_of(given)
        if command in COMMANDS:
            require(f"rcmqp {command}", *COMMANDS[command][1])
        parser = build_parser()
        args = parser.parse_args(_with_config(parser, given))
    except SystemExit as stop:  # argparse printed the usage error (exit 2) or the help (exit 0)
        return stop.code
    except RcmqpError as err:
        print(f"rcmqp: error: {err}", file=sys.stderr)
        return 2
    started = time.time()
    try:
        _write_settings(parser, args)
        return args.func(args)
    except RcmqpError as err:
        print(f"rcmqp: error: {err}", file=sys.stderr)
        return 2
    finally:
        _stamp_metrics(args, started, ["rcmqp", *given])


def _time_bound(args: argparse.Namespace) -> str:
    """How the command's QP stages were bounded."""
    if getattr(args, "backend", None) != "qp":
        return "closed form: no iterative solver"
    from rcmqp.cli.options import budget_from

    return budget_from(args, robot=args.command == "robot").describe()


def _stamp_metrics(args: argparse.Namespace, since: float, command: list[str]) -> None:
    """Add the ``run`` section to every metrics.json the command wrote under its output folder."""
    out = getattr(args, "out", None)
    if out is None or not Path(out).is_dir():
        return
    info = run_info(command, getattr(args, "solver", None), _time_bound(args))
    for path in Path(out).rglob("metrics.json"):
        if path.stat().st_mtime >= since - 1.0:
            metrics = json.loads(path.read_text())
            if isinstance(metrics, dict):
                write_json(path, {"run": info, **{k: v for k, v in metrics.items() if k != "run"}})


if __name__ == "__main__":
    sys.exit(main())
