"""Command line: ``rcmqp run spiral --alpha 0.5 --out DIR`` and friends."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from rcmqp.app.controllers import CONTROLLERS, check_holds_gravity, make_controller_backend
from rcmqp.app.experiments import EXPERIMENTS
from rcmqp.app.session import prepare_out, run_and_write
from rcmqp.cli.experiments import add_experiment_options, add_table_command, cmd_experiment
from rcmqp.cli.options import add_controller_options, add_scenario_options, add_watch_options, scenario_from, watch_from
from rcmqp.cli.platform import add_platform_options, cmd_platform
from rcmqp.cli.report import add_report_command
from rcmqp.cli.robot import add_robot_command
from rcmqp.cli.robustness import add_robustness_command
from rcmqp.cli.status import stop_exit_code
from rcmqp.cli.tune import add_tune_command
from rcmqp.exceptions import RcmqpError


def _cmd_run(args: argparse.Namespace) -> int:
    if args.scenario in EXPERIMENTS:
        return cmd_experiment(args)
    if args.scenario == "platform":
        return cmd_platform(args)
    scenario = scenario_from(args)
    prepare_out(args.out)
    robot = scenario.robot()
    backend, residual = make_controller_backend(
        args.controller, args.backend, args.solver, robot, args.torque_limit_scale
    )
    limits = robot.limits.scaled_torque(args.torque_limit_scale) if args.torque_limit_scale else None
    if limits is not None:
        check_holds_gravity(robot, limits.tau_max, scenario.q0, f"--torque-limit-scale {args.torque_limit_scale}")
    metrics = run_and_write(replace(scenario, residual=residual), args.out, backend, not args.no_progress,
                            name=args.scenario, limits=limits, watch=watch_from(args))
    keys = ("tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_peak_nm", "control_step_median_us",
            "max_torque_limit_violation_nm")
    print(json.dumps({k: metrics[k] for k in keys}, indent=1))
    video = f" and {args.video}" if args.video else ""
    print(f"wrote {Path(args.out) / 'metrics.json'}, log.npz, table.md and plots{video}")
    return stop_exit_code({args.scenario: metrics})


def _cmd_compare(args: argparse.Namespace) -> int:
    from rcmqp.app.compare import compare

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown or not names:
        raise RcmqpError(f"unknown controllers {unknown}; available: {', '.join(CONTROLLERS)}")
    scenario = scenario_from(args)
    prepare_out(args.out)
    results = compare(scenario, names, args.out, not args.no_progress)
    print((Path(args.out) / "comparison.md").read_text())
    return stop_exit_code(results) if results else 1


def add_bench_command(sub) -> None:
    """``rcmqp bench --out DIR [--quick]``: per-step timing of every backend, scaling and simulation
    throughput (see :mod:`rcmqp.bench.suite`)."""
    from rcmqp.bench.suite import add_arguments, run_from_args

    p = sub.add_parser("bench", help="time the control step of every backend, scaling and simulation throughput")
    add_arguments(p)
    p.set_defaults(func=run_from_args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rcmqp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario in MuJoCo and write metrics, log and plots")
    run.add_argument("scenario", choices=["spiral", "platform", *EXPERIMENTS], help="scenario name")
    run.add_argument("--out", required=True, help="output directory")
    add_scenario_options(run)
    add_controller_options(run)
    add_experiment_options(run)
    add_platform_options(run)
    add_watch_options(run)
    run.set_defaults(func=_cmd_run)
    add_table_command(sub, add_scenario_options)
    cmp = sub.add_parser("compare", help="run several controllers on one scenario and compare them")
    cmp.add_argument("scenario", choices=["spiral"], help="scenario name")
    cmp.add_argument("--controllers", default="P,Z,UK", help="comma-separated, from " + ", ".join(CONTROLLERS))
    cmp.add_argument("--out", required=True, help="output directory")
    add_scenario_options(cmp)
    cmp.set_defaults(func=_cmd_compare)
    add_robot_command(sub)
    add_report_command(sub)
    add_bench_command(sub)
    add_tune_command(sub)
    add_robustness_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except RcmqpError as err:
        print(f"rcmqp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
