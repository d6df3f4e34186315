"""Command line: ``rcmqp run spiral --alpha 0.5 --out DIR`` and friends."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from rcmqp.controllers import CONTROLLERS, make_controller_backend
from rcmqp.exceptions import RcmqpError
from rcmqp.experiments import EXPERIMENTS, add_experiment_options, add_table_command, cmd_experiment
from rcmqp.run import run_and_write
from rcmqp.scenario import SpiralScenario


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every spiral-based command."""
    p.add_argument("--alpha", type=float, default=0.5, help="insertion factor: trocar α·L from the tip (default 0.5)")
    p.add_argument("--duration", type=float, default=20.0, help="spiral duration T [s] (default 20)")
    p.add_argument("--turns", type=float, default=4.0, help="helix turns (default 4)")
    p.add_argument("--kp-rcm", type=float, default=1500.0, help="RCM stiffness [N/m] (default 1500)")
    p.add_argument("--kp-tip", type=float, default=1000.0, help="tip stiffness [N/m] (default 1000)")
    p.add_argument("--kp-null", type=float, default=5.0, help="null-space stiffness [N m/rad] (default 5)")
    p.add_argument("--tissue-stiffness", type=float, default=300.0, help="trocar tissue [N/m], 0 = off (default 300)")
    p.add_argument("--tissue-damping", type=float, default=5.0, help="trocar tissue [N s/m] (default 5)")
    p.add_argument("--trocar-amplitude", type=float, default=0.0, help="trocar motion along z [m] (default 0)")
    p.add_argument("--trocar-frequency", type=float, default=0.2, help="trocar motion frequency [Hz] (default 0.2)")
    p.add_argument("--tool-mass", type=float, default=0.2, help="tool mass [kg] (default 0.2)")
    p.add_argument("--trocar-offset", type=float, default=0.0,
                   help="trocar off the shaft at the start [m], at most 0.005 (default 0)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def scenario_from(args: argparse.Namespace) -> SpiralScenario:
    return SpiralScenario(
        alpha=args.alpha, duration=args.duration, turns=args.turns, kp_rcm=args.kp_rcm, kp_tip=args.kp_tip,
        kp_null=args.kp_null, tissue_stiffness=args.tissue_stiffness, tissue_damping=args.tissue_damping,
        trocar_amplitude=args.trocar_amplitude, trocar_frequency=args.trocar_frequency, tool_mass=args.tool_mass,
        trocar_offset=args.trocar_offset,
    )


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """Which controller and backend compute the torque."""
    p.add_argument("--controller", choices=CONTROLLERS, default="P", help="P (proposed), Z, UK or UK-original")
    p.add_argument("--backend", choices=["closed-form", "compiled", "qp"], default="closed-form",
                   help="closed form, the same compiled with casadi (P only), or a QP (P only)")
    p.add_argument("--solver", default=None, help="QP solver: proxsuite (default), a qpsolvers name, casadi:<plugin>")
    p.add_argument("--torque-limit-scale", type=float, default=None,
                   help="scale the FR3 torque limits (QP: constraints; closed forms: clipping)")


def _cmd_run(args: argparse.Namespace) -> int:
    if args.scenario in EXPERIMENTS:
        return cmd_experiment(args)
    scenario = scenario_from(args)
    robot = scenario.robot()
    backend, residual = make_controller_backend(
        args.controller, args.backend, args.solver, robot, args.torque_limit_scale
    )
    limits = robot.limits.scaled_torque(args.torque_limit_scale) if args.torque_limit_scale else None
    metrics = run_and_write(replace(scenario, residual=residual), args.out, backend, not args.no_progress,
                            name=args.scenario, limits=limits)
    keys = ("tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_peak_nm", "control_step_median_us",
            "max_torque_limit_violation_nm")
    print(json.dumps({k: metrics[k] for k in keys}, indent=1))
    print(f"wrote {Path(args.out) / 'metrics.json'}, log.npz, table.md and plots")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from rcmqp.compare import compare

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown or not names:
        raise RcmqpError(f"unknown controllers {unknown}; available: {', '.join(CONTROLLERS)}")
    results = compare(scenario_from(args), names, args.out, not args.no_progress)
    print((Path(args.out) / "comparison.md").read_text())
    return 0 if results else 1


def add_robot_command(sub) -> None:
    """``rcmqp robot --ip IP --scenario spiral [--dry-run]``: the same loop on the FR3 or, paced to
    the wall clock, against the simulation (issue 7)."""
    p = sub.add_parser("robot", help="run a scenario on the FR3 (pylibfranka) or as a timed dry run in MuJoCo")
    p.add_argument("--ip", default=None, help="robot (FCI) address; without it the run is a dry run")
    p.add_argument("--scenario", choices=["spiral"], default="spiral", help="scenario name (default spiral)")
    p.add_argument("--out", default=None, help="output directory for log.npz and metrics.json (default: none)")
    p.add_argument("--dry-run", action="store_true", help="run against the simulation at wall-clock 1 kHz")
    p.add_argument("--ramp-time", type=float, default=None,
                   help="ramp-in of the command from zero torque [s] (default 0.5; 0 = off)")
    p.add_argument("--budget-us", type=float, default=1000.0, help="watchdog budget per step [µs] (default 1000)")
    p.add_argument("--no-pace", action="store_true", help="dry run: do not pace to the wall clock")
    p.add_argument("--realtime-ignore", action="store_true",
                   help="robot: accept a non-real-time kernel (pylibfranka RealtimeConfig.kIgnore)")
    p.add_argument("--yes", action="store_true", help="robot: do not ask for confirmation before moving")
    add_scenario_options(p)
    add_controller_options(p)

    def run(args: argparse.Namespace) -> int:
        from rcmqp.loop import PacedRobot, SimulatedRobot, run_session
        from rcmqp.safety import DEFAULT_RAMP_TIME, SafetyLayer, SafetyStop

        scenario = scenario_from(args)
        backend, residual = make_controller_backend(
            args.controller, args.backend, args.solver, scenario.robot(), args.torque_limit_scale
        )
        scenario = replace(scenario, residual=residual)
        safety = SafetyLayer(ramp_time=DEFAULT_RAMP_TIME if args.ramp_time is None else args.ramp_time,
                             step_budget=args.budget_us * 1e-6)
        dry = args.dry_run or args.ip is None
        if dry:
            controller, simulation = scenario.build(backend)
            io = SimulatedRobot(simulation) if args.no_pace else PacedRobot(SimulatedRobot(simulation))
            what = "dry run (simulation" + (")" if args.no_pace else ", paced to 1 kHz wall clock)")
        else:
            from rcmqp.franka import FrankaRobot

            io = FrankaRobot(args.ip, realtime=not args.realtime_ignore, dt=scenario.dt)
            q0, dq0 = io.initial_state()
            if np.max(np.abs(dq0)) > 0.05:
                raise RcmqpError(f"the robot is moving (|dq| up to {np.max(np.abs(dq0)):.3f} rad/s); start at rest")
            scenario = replace(scenario, q0=q0)  # trocar and references from where the arm is
            controller, _ = scenario.build(backend)
            what = f"FR3 at {args.ip}"
            if not args.yes and input(f"torque control of the {what} for {scenario.duration} s; "
                                      "workspace clear, E-stop in hand? [y/N] ").strip().lower() != "y":
                print("aborted")
                return 1
        print(f"rcmqp robot: {what}, {scenario.steps} steps, ramp-in {safety.ramp_time} s, "
              f"budget {args.budget_us:.0f} µs")
        try:
            _, metrics = run_session(controller, io, scenario.steps, safety, args.out, not args.no_progress,
                                     args.scenario, scenario.alpha)
        except KeyboardInterrupt:
            print(f"interrupted; command ramped to zero. {safety.report()['steps']} steps"
                  + (f" logged in {args.out}" if args.out else ""), file=sys.stderr)
            return 130
        except SafetyStop as stop:
            print(f"rcmqp: safety stop: {stop.reason} at step {stop.step}", file=sys.stderr)
            return 3
        except RuntimeError as err:  # libfranka's Control/Network/Realtime exceptions
            if dry:
                raise
            print(f"rcmqp: robot error: {type(err).__name__}: {err}; {safety.report()['steps']} steps"
                  + (f" logged in {args.out}" if args.out else ""), file=sys.stderr)
            return 4
        report = metrics["safety"]
        keys = ("tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_peak_nm", "torque_rate_max_abs_nm_s")
        print(json.dumps({k: metrics[k] for k in keys}, indent=1))
        period, compute, busy = report["period"], report["compute"], report["busy"]
        print(f"step period [µs]: median {period['median_us']:.1f}, p99 {period['p99_us']:.1f}, "
              f"max {period['max_us']:.1f}; jitter |period − median| p99 {report['period_jitter']['p99_us']:.1f}, "
              f"max {report['period_jitter']['max_us']:.1f}")
        print(f"compute (read → write) [µs]: median {compute['median_us']:.1f}, p99 {compute['p99_us']:.1f}, "
              f"max {compute['max_us']:.1f}; whole step busy p99 {busy['p99_us']:.1f}, max {busy['max_us']:.1f}")
        print(f"watchdog overruns (> {args.budget_us:.0f} µs): {report['watchdog_overruns']}, missed cycles: "
              f"{metrics.get('missed_cycles', 0)}, rate-limited steps: {report['rate_limited_steps']}, "
              f"clipped steps: {report['clipped_steps']}")
        if args.out:
            print(f"wrote {Path(args.out) / 'metrics.json'} and log.npz")
        return 0

    p.set_defaults(func=run)


def add_bench_command(sub) -> None:
    """``rcmqp bench --out DIR [--quick]``: per-step timing of every backend, scaling and simulation
    throughput (issue 6; see :mod:`rcmqp.bench`)."""
    from rcmqp.bench import add_arguments, run_from_args

    p = sub.add_parser("bench", help="time the control step of every backend, scaling and simulation throughput")
    add_arguments(p)
    p.set_defaults(func=run_from_args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rcmqp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario in MuJoCo and write metrics, log and plots")
    run.add_argument("scenario", choices=["spiral", *EXPERIMENTS], help="scenario name")
    run.add_argument("--out", required=True, help="output directory")
    add_scenario_options(run)
    add_controller_options(run)
    add_experiment_options(run)
    run.set_defaults(func=_cmd_run)
    add_table_command(sub, add_scenario_options)
    cmp = sub.add_parser("compare", help="run several controllers on one scenario and compare them")
    cmp.add_argument("scenario", choices=["spiral"], help="scenario name")
    cmp.add_argument("--controllers", default="P,Z,UK", help="comma-separated, from " + ", ".join(CONTROLLERS))
    cmp.add_argument("--out", required=True, help="output directory")
    add_scenario_options(cmp)
    cmp.set_defaults(func=_cmd_compare)
    add_robot_command(sub)
    add_bench_command(sub)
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
