"""``rcmqp robot``: the control loop on the FR3 (pylibfranka) or as a paced dry run in MuJoCo."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import replace
from pathlib import Path

from rcmqp.app.backend_choice import check_holds_gravity
from rcmqp.app.demand import spiral_demand
from rcmqp.cli.main import SAFETY_STOP_EXIT
from rcmqp.cli.options import add_controller_options, add_scenario_options, backend_choice, scenario_from
from rcmqp.cli.types import host, number, output_dir
from rcmqp.exceptions import RcmqpError
from rcmqp.extras import require

OPEN_ENDED_TRAJECTORY = 20.0
"""Trajectory length [s] of a session run until stopped (``--duration 0``)."""


def add_robot_command(sub) -> None:
    """``rcmqp robot --ip IP --scenario spiral [--dry-run]``: the same loop on the FR3 or, paced to
    the wall clock, against the simulation."""
    p = sub.add_parser("robot", help="run a scenario on the FR3 (pylibfranka) or as a timed dry run in MuJoCo",
                       description="--duration 0 runs until stopped (Ctrl-C, SIGTERM or SIGHUP).")
    p.add_argument("--ip", type=host, default=None, help="robot (FCI) address; without it the run is a dry run")
    p.add_argument("--scenario", choices=["spiral"], default="spiral", help="scenario name (default spiral)")
    p.add_argument("--out", type=output_dir, default=None,
                   help="output directory for log.h5 (streamed), metrics.json and, up to 2 min, log.npz")
    p.add_argument("--dry-run", action="store_true", help="run against the simulation at wall-clock 1 kHz")
    p.add_argument("--ramp-time", type=number(0, 10), default=None,
                   help="ramp-in of the command from zero torque [s] in [0, 10] (default 0.5; 0 = off)")
    p.add_argument("--budget-us", type=number(1, 1e6), default=1000.0,
                   help="watchdog budget per step [µs] in [1, 1e6] (default 1000)")
    p.add_argument("--no-pace", action="store_true", help="dry run: do not pace to the wall clock")
    p.add_argument("--realtime-ignore", action="store_true",
                   help="robot: accept a non-real-time kernel (pylibfranka RealtimeConfig.kIgnore)")
    p.add_argument("--yes", action="store_true", help="robot: do not ask for confirmation before moving")
    p.add_argument("--observer-gain", type=number(0.0, 1e4, low_open=True), default=None,
                   help="add the momentum observer's compensation, gain K_O [1/s] in (0, 1e4] (default: off)")
    add_scenario_options(p, session=True)
    add_controller_options(p)

    def run(args: argparse.Namespace) -> int:
        from rcmqp.runtime.loop import Interrupted, PacedRobot, SimulatedRobot, run_session
        from rcmqp.runtime.safety import DEFAULT_RAMP_TIME, SafetyLayer, SafetyStop

        dry = args.dry_run or args.ip is None  # the simulated twin; the FR3 needs the core and the franka extra only
        misplaced = [o for o, given in (("--no-pace", args.no_pace and not dry),
                                        ("--realtime-ignore", args.realtime_ignore and dry)) if given]
        if misplaced:  # each acts on one kind of run only
            raise RcmqpError(f"{misplaced[0]} applies to {'a dry run' if not dry else 'the robot (--ip)'} only")
        require(f"rcmqp robot {'--dry-run' if args.dry_run else 'without --ip (a dry run)' if dry else '--ip'}",
                "sim" if dry else "franka")
        until_stopped = args.duration == 0  # the trajectory then lasts the default; trocar and tip held after it
        if until_stopped:
            args = argparse.Namespace(**{**vars(args), "duration": OPEN_ENDED_TRAJECTORY})
        scenario = scenario_from(args)
        if not dry and scenario.robot_name != "panda":
            raise RcmqpError(f"the robot adapter drives a Franka FR3 (--robot panda), not {scenario.robot_name!r}; "
                             "use --dry-run for other arms")
        robot = scenario.robot()
        choice = backend_choice(args, robot=True)
        backend, residual = choice.build(robot), choice.residual
        scenario = replace(scenario, residual=residual)
        if args.observer_gain:
            from rcmqp.solvers.observer import ObservedBackend

            if args.ramp_time != 0:  # the ramp-in holds the controller's clock, the estimate needs it to run
                raise RcmqpError("--observer-gain needs --ramp-time 0 (its state estimate needs the clock to advance)")
            backend = ObservedBackend(backend, args.observer_gain, history=False)  # memory bounded however long
        limits, what_limits = choice.limits(robot), f"--torque-limit-scale {args.torque_limit_scale}"
        if limits is not None:  # at the nominal start before any work; on the FR3 again where the arm is
            check_holds_gravity(robot, limits.tau_max, scenario.q0, what_limits)
        safety = SafetyLayer.from_limits(robot.limits,
                                         ramp_time=DEFAULT_RAMP_TIME if args.ramp_time is None else args.ramp_time,
                                         step_budget=args.budget_us * 1e-6)
        if dry:
            controller, simulation = scenario.build(backend)
            io = SimulatedRobot(simulation) if args.no_pace else PacedRobot(SimulatedRobot(simulation))
            what = "dry run (simulation" + (")" if args.no_pace else ", paced to 1 kHz wall clock)")
        else:
            from rcmqp.runtime.franka import FrankaRobot, check_start

            io = FrankaRobot(args.ip, realtime=not args.realtime_ignore, dt=scenario.dt)
            q0, dq0 = io.initial_state()
            check_start(q0, dq0, scenario.q0)
            if limits is not None:
                check_holds_gravity(robot, limits.tau_max, q0, what_limits)
            scenario = replace(scenario, q0=q0)  # trocar and references from where the arm is
            controller = scenario.controller(backend)
            what = f"FR3 at {args.ip}"
        demand = spiral_demand(scenario, backend.capabilities.limits, limits)  # warns on stderr
        if not dry:
            length = "until stopped" if until_stopped else f"for {scenario.duration} s"
            if not args.yes and input(f"torque control of the {what} {length}; "
                                      "workspace clear, E-stop in hand? [y/N] ").strip().lower() != "y":
                print("aborted")
                return 1
        steps = None if until_stopped else scenario.steps
        print(f"rcmqp robot: {what}, {'until stopped' if until_stopped else f'{steps} steps'}, ramp-in "
              f"{safety.ramp_time} s, budget {args.budget_us:.0f} µs")
        logged = f" logged in {args.out}" if args.out else ""
        try:
            _, metrics = run_session(controller, io, steps, safety, args.out, not args.no_progress, args.scenario,
                                     scenario.alpha, {"reference_demand": demand, "arm": scenario.arm(),
                                      "gains": scenario.gain_record()})
        except KeyboardInterrupt as err:
            signum = err.signum if isinstance(err, Interrupted) else signal.SIGINT
            print(f"interrupted ({signal.Signals(signum).name}); command ramped to zero. {safety.steps} steps{logged}",
                  file=sys.stderr)
            return 128 + signum
        except SafetyStop as stop:
            print(f"rcmqp: safety stop: {stop.reason} at step {stop.step}", file=sys.stderr)
            return SAFETY_STOP_EXIT
        except RuntimeError as err:  # libfranka's Control/Network/Realtime exceptions
            if dry:
                raise
            reflex = type(err).__name__ == "ControlException"  # the robot's own safety stop (a reflex)
            print(f"rcmqp: robot {'stopped' if reflex else 'error'}: {type(err).__name__}: {err}; {safety.steps} steps"
                  f"{logged}", file=sys.stderr)
            return SAFETY_STOP_EXIT if reflex else 4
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
            print(f"wrote {Path(args.out) / 'metrics.json'} and the log")
        return 0

    p.set_defaults(func=run, replayable=False)  # no config.toml: a replayed file must not carry --ip and --yes

