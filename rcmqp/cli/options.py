"""Options shared by the commands: the spiral scenario, the arm, the controller / backend choice."""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from rcmqp.app.backend_choice import BackendChoice
from rcmqp.app.gains import GainSchedule, GainSet, load_gains, load_schedule
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.types import MAX_DURATION, existing_file, number, numbers, text
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.catalog import ARMS
from rcmqp.model.description import ToolSpec
from rcmqp.model.robot import RobotFile
from rcmqp.solvers.qp.budget import ROBOT_DEADLINE, Budget
from rcmqp.solvers.registry import CONTROLLERS, entry
from rcmqp.solvers.tank import TankSettings

MAX_SESSION = 1e6
"""Longest robot session [s] (about 11 days): its log streams to disk, its memory does not grow."""


def add_scenario_options(p: argparse.ArgumentParser, session: bool = False) -> None:
    """Options shared by every spiral-based command (``session``: a robot session, which may be open-ended)."""
    gain = number(0, 1e6, low_open=True)
    p.add_argument("--alpha", type=number(0, 1, True, True), default=None,
                   help="insertion factor in (0, 1): trocar α·L from the tip (default 0.5)")
    if session:
        p.add_argument("--duration", type=number(0, MAX_SESSION), default=20.0,
                       help=f"session length [s] in [0, {MAX_SESSION:g}], 0: until stopped (default 20)")
    else:
        p.add_argument("--duration", type=number(0, MAX_DURATION, low_open=True), default=20.0,
                       help=f"spiral duration T [s], at most {MAX_DURATION:g} (default 20)")
    p.add_argument("--turns", type=number(0, 100, low_open=True), default=4.0, help="helix turns (default 4)")
    p.add_argument("--kp-rcm", type=gain, default=1500.0, help="RCM stiffness [N/m] (default 1500)")
    p.add_argument("--kp-tip", type=gain, default=1000.0, help="tip stiffness [N/m] (default 1000)")
    p.add_argument("--kp-null", type=gain, default=5.0, help="null-space stiffness [N m/rad] (default 5)")
    p.add_argument("--tissue-stiffness", type=number(0, 1e5), default=300.0,
                   help="trocar tissue [N/m], 0 = off (default 300)")
    p.add_argument("--tissue-damping", type=number(0, 1e4), default=5.0, help="trocar tissue [N s/m] (default 5)")
    p.add_argument("--trocar-amplitude", type=number(0, 0.1), default=None,
                   help="trocar motion along z [m] (default 0)")
    p.add_argument("--trocar-frequency", type=number(0, 10, low_open=True), default=None,
                   help="trocar motion frequency [Hz] (default 0.2)")
    p.add_argument("--trocar-offset", type=number(0, 0.005), default=0.0,
                   help="trocar off the shaft at the start [m], at most 0.005 (default 0)")
    p.add_argument("--robot", choices=list(ARMS), default="panda", metavar="NAME",
                   help="arm of example-robot-data (>= 6 joints) with its tool mount, limits and start pose: "
                        + ", ".join(ARMS) + " (default panda)")
    gains = p.add_mutually_exclusive_group()
    gains.add_argument("--gains", type=existing_file, default=None, metavar="FILE",
                       help="gain file (best_gains.json of rcmqp tune): replaces --kp-* and sets the observer gain")
    gains.add_argument("--gain-schedule", type=existing_file, default=None, metavar="FILE",
                       help="gain schedule (gain_schedule.json of rcmqp tune --alphas): gains from the measured depth")
    p.add_argument("--timing", choices=["trapezoid", "smooth"], default="trapezoid",
                   help="the spiral's timing: the paper's trapezoid (default) or its jerk-bounded variant")
    p.add_argument("--tank", type=_tank_levels, nargs="?", const=[], default=None, metavar="MIN,INITIAL,MAX",
                   help="an energy tank keeps the null-space compliance passive; levels [J] (default "
                        f"{TankSettings.minimum:g},{TankSettings.initial:g},{TankSettings.maximum:g}; docs/energy.md)")
    add_robot_file_options(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


LIMIT_OPTIONS = {"dq_max": ("--velocity-limit", "velocity limit [rad/s]"),
                 "tau_max": ("--effort-limit", "effort limit [N m]"),
                 "tau_rate_max": ("--torque-rate-limit", "torque-rate limit [N m/s]")}
"""The limit overrides of an arm file by limit key: option and what it sets."""


def add_robot_file_options(p: argparse.ArgumentParser) -> None:
    """The tool's mass and an arm from a URDF or MJCF file instead of a catalog arm."""
    p.add_argument("--tool-mass", type=number(0, 5, low_open=True), default=0.2, help="tool mass [kg] (default 0.2)")
    file = p.add_mutually_exclusive_group()
    file.add_argument("--urdf", type=existing_file, default=None, metavar="PATH", help="the arm's URDF file")
    file.add_argument("--mjcf", type=existing_file, default=None, metavar="PATH",
                      help="the arm's MJCF file (MuJoCo simulates it, pinocchio reads the same)")
    p.add_argument("--flange", type=text, default=None, help="with --urdf/--mjcf: the link or body the tool goes on")
    p.add_argument("--tool-length", type=number(0, 2, low_open=True), default=None,
                   help=f"with --urdf/--mjcf: the tool length [m], in (0, 2] (default {ToolSpec.length:g}; a catalog "
                        "arm has its own)")
    p.add_argument("--start-q", type=numbers(-100, 100), default=None, metavar="Q1,Q2,...",
                   help="with --urdf/--mjcf: the start pose [rad], one value per joint")
    for option, what in LIMIT_OPTIONS.values():
        p.add_argument(option, type=numbers(0, 1e6, low_open=True), default=None,
                       help=f"with --urdf/--mjcf: the {what}, one value or one per joint (default: the file's)")


def arm_from(args: argparse.Namespace) -> dict:
    """The :class:`SpiralScenario` fields of the arm: the tool mass and, with --urdf/--mjcf, the file (read and
    checked here, before any long work) and the start pose."""
    path = getattr(args, "urdf", None) or getattr(args, "mjcf", None)
    given = {key: getattr(args, option[2:].replace("-", "_")) for key, (option, _) in LIMIT_OPTIONS.items()}
    if path is None:
        file_only = {"--flange": args.flange, "--start-q": args.start_q, "--tool-length": args.tool_length,
                     **{LIMIT_OPTIONS[key][0]: values for key, values in given.items()}}
        named = [option for option, value in file_only.items() if value is not None]
        if named:
            raise InvalidInputError(f"{', '.join(named)} applies to an arm from --urdf or --mjcf only")
        return {"tool_mass": args.tool_mass}
    if args.flange is None or args.start_q is None:
        raise InvalidInputError("an arm from --urdf or --mjcf needs --flange and --start-q")
    limits = tuple((key, tuple(values)) for key, values in given.items() if values is not None)
    robot_file = RobotFile(str(path), args.flange, args.tool_length or ToolSpec.length, limits)
    robot = robot_file.load(args.tool_mass)
    if robot.n != len(args.start_q):
        raise InvalidInputError(f"--start-q: {path} has {robot.n} joints, got {len(args.start_q)}")
    return {"tool_mass": args.tool_mass, "robot_file": robot_file, "q0": np.array(args.start_q)}


GIVEN_ONLY = ("alpha", "trocar_amplitude", "trocar_frequency")
"""Scenario options whose default is None on the command line, so that an experiment can tell
whether the user gave them (``None``: the SpiralScenario default, or the experiment's own)."""


def scenario_from(args: argparse.Namespace) -> SpiralScenario:
    given = {name: getattr(args, name) for name in GIVEN_ONLY if getattr(args, name) is not None}
    scenario = SpiralScenario(
        **given, duration=args.duration, turns=args.turns, kp_rcm=args.kp_rcm, kp_tip=args.kp_tip,
        kp_null=args.kp_null, tissue_stiffness=args.tissue_stiffness, tissue_damping=args.tissue_damping,
        trocar_offset=args.trocar_offset, robot_name=args.robot, timing=args.timing, **arm_from(args),
    )
    if getattr(args, "tank", None) is not None:
        scenario = replace(scenario, tank=tank_from(args.tank))
    tuned = gain_file(args)
    if tuned is not None:
        fields = tuned.scenario_fields() if isinstance(tuned, GainSet) else {"gain_schedule": tuned}
        scenario = replace(scenario, **fields)
    return scenario


def _tank_levels(text: str) -> list[float]:
    """Levels [J] of ``--tank``; empty (as a settings file writes the bare option): the defaults."""
    return [] if not text.strip() else numbers(0, 1e3)(text)


def tank_from(levels: list[float]) -> TankSettings:
    """The tank of ``--tank`` (no levels: the defaults)."""
    if len(levels) not in (0, 3):
        raise InvalidInputError(f"--tank takes three levels MIN,INITIAL,MAX [J], got {len(levels)}")
    try:
        return TankSettings(*levels)
    except InvalidInputError as err:
        raise InvalidInputError(f"--tank: {err}") from None


def gain_file(args: argparse.Namespace) -> GainSet | GainSchedule | None:
    """The gains of ``--gains`` or the schedule of ``--gain-schedule`` (None: neither given)."""
    option, load, path = (("--gains", load_gains, args.gains) if args.gains is not None
                          else ("--gain-schedule", load_schedule, args.gain_schedule))
    try:
        return None if path is None else load(path)
    except InvalidInputError as err:
        raise InvalidInputError(f"{option}: {err}") from None


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """Which controller and backend compute the torque."""
    p.add_argument("--controller", choices=CONTROLLERS, default="P", help="P (proposed), Z, UK or UK-original")
    p.add_argument("--backend", choices=["closed-form", "compiled", "qp"], default="closed-form",
                   help="closed form, the same compiled with casadi (P only), or a QP (P only)")
    p.add_argument("--solver", type=text, default=None,
                   help="QP solver: proxsuite (default), a qpsolvers name, casadi:<plugin>, compiled:<plugin>")
    p.add_argument("--torque-limit-scale", type=number(0, 10, low_open=True), default=None,
                   help="scale the FR3 torque limits, in (0, 10] (QP: constraints; closed forms: clipping)")
    p.add_argument("--time-budget-us", type=number(1.0, 1e6), default=None,
                   help="QP: bound each step by this wall-clock deadline [µs], in [1, 1e6] (results then depend on "
                        "the machine's load) instead of the deterministic work cap")


def budget_from(args: argparse.Namespace, robot: bool = False) -> Budget:
    """The QP budget of ``--time-budget-us``: a deadline if given (on the robot by default), else the work cap."""
    if getattr(args, "time_budget_us", None) is not None:
        return Budget.wall_clock(args.time_budget_us, "--time-budget-us")
    return Budget(seconds=ROBOT_DEADLINE) if robot else Budget()


def backend_choice(args: argparse.Namespace, robot: bool = False) -> BackendChoice:
    """The backend of --controller, --backend and --solver (checked against the registry), --torque-limit-scale
    and the QP budget (``robot``: a wall-clock deadline by default)."""
    controller, backend, solver = args.controller, args.backend, args.solver
    qp_only = [o for o, v in (("--solver", solver), ("--time-budget-us", args.time_budget_us)) if v is not None]
    if backend == "qp":
        if controller != "P":
            raise InvalidInputError(f"controller {controller} has no QP form; use --backend closed-form")
        name, solver = "qp", solver or "proxsuite"
    elif qp_only:
        raise InvalidInputError(f"{' and '.join(qp_only)} {'apply' if len(qp_only) > 1 else 'applies'} to --backend "
                                "qp only")
    elif backend == "compiled" and controller != "P":
        raise InvalidInputError(f"controller {controller} has no compiled form; use --backend closed-form")
    else:
        name = "compiled" if backend == "compiled" else controller
    try:
        entry(name, solver)  # an unknown solver is named before any work
    except InvalidInputError as err:
        raise InvalidInputError(f"--solver: {err}") from None
    return BackendChoice(name, solver, args.torque_limit_scale, budget_from(args, robot))
