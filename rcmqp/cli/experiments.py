"""``rcmqp run NAME`` (every experiment of the registry), ``rcmqp table`` and ``rcmqp compare``: options, setup,
report."""

from __future__ import annotations

import argparse
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

from rcmqp.app.experiments import EXPERIMENTS, BackendChoice, Realism, Setup
from rcmqp.app.experiments.common import notes_md
from rcmqp.app.plots import plot_overlay
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import Watch, metrics_table, run_and_write
from rcmqp.cli import options
from rcmqp.cli.main import stop_exit_code
from rcmqp.cli.types import names, new_file, number, output_dir
from rcmqp.extras import require
from rcmqp.io import write_json
from rcmqp.model.catalog import ARMS
from rcmqp.sim.render import VideoSettings
from rcmqp.sim.scene import CAMERAS
from rcmqp.sim.sensing import Sensing
from rcmqp.solvers.observer import DEFAULT_GAIN
from rcmqp.solvers.registry import CONTROLLERS, entry, make_backend


def add_experiment_options(p: argparse.ArgumentParser) -> None:
    """Realism switches and experiment settings (ignored by ``run spiral``)."""
    g = p.add_argument_group("experiments (insertion, moving-trocar, flange-push, nullspace-push, table)")
    g.add_argument("--ideal", action="store_true", help="switch all realism off")
    g.add_argument("--no-friction", action="store_true", help="no joint friction / armature in the simulated arm")
    g.add_argument("--no-mismatch", action="store_true", help="controller model masses exact (default +10 %%)")
    g.add_argument("--no-noise", action="store_true", help="no encoder noise, true joint velocity")
    g.add_argument("--no-delay", action="store_true", help="no command delay (default one period)")
    g.add_argument("--no-rate-limit", action="store_true", help="no torque-rate limit (default 1000 N m/s)")
    g.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=0, help="encoder-noise seed (default 0)")
    g.add_argument("--observer-gain", type=number(0, 1e4, low_open=True), default=DEFAULT_GAIN,
                   help=f"momentum observer K_O [1/s] (flange-push, and --with-observer; default {DEFAULT_GAIN:g})")
    g.add_argument("--with-observer", action="store_true",
                   help="also compensate with the observer in insertion / moving-trocar / table")
    g.add_argument("--push-force", type=number(0, 200, low_open=True), default=None,
                   help="peak push [N], in (0, 200] (flange-push default 8, nullspace-push default 6)")


def watch_from(args: argparse.Namespace) -> Watch | None:
    if args.video is not None:
        require("--video", "video")
    video = VideoSettings(Path(args.video), camera=args.camera) if args.video else None
    return Watch(viewer=args.viewer, video=video) if args.viewer or video else None


def realism_from(args: argparse.Namespace) -> Realism:
    if args.ideal:
        return Realism.ideal()
    realism = Realism()
    s = realism.sensing
    sensing = Sensing(
        noise_std=0.0 if args.no_noise else s.noise_std,
        velocity_cutoff_hz=None if args.no_noise else s.velocity_cutoff_hz,
        delay_steps=0 if args.no_delay else s.delay_steps,
        torque_rate_limit=None if args.no_rate_limit else s.torque_rate_limit,
        seed=args.seed,
    )
    return replace(
        realism, joints=None if args.no_friction else realism.joints, sensing=sensing,
        link_mass_scale=1.0 if args.no_mismatch else realism.link_mass_scale,
        tool_mass_scale=1.0 if args.no_mismatch else realism.tool_mass_scale,
    )


def _observer_gain(args: argparse.Namespace) -> float | None:
    """A gain file's observer gain, else --observer-gain with --with-observer, else None."""
    tuned = getattr(options.gain_file(args), "observer_gain", None)
    return tuned if tuned is not None else args.observer_gain if args.with_observer else None


def setup_from(args: argparse.Namespace, name: str, parser: argparse.ArgumentParser) -> Setup:
    """The :class:`Setup` of experiment ``name`` from the command line of ``parser``."""
    given = {a.dest: getattr(args, a.dest) for a in parser._actions
             if a.option_strings and a.dest in args and getattr(args, a.dest) != a.default}
    platform = {"robots": tuple(args.robots), "clearance": not args.no_clearance, "d_min": args.d_min,
                "pan": args.pan, "compare": not args.no_compare, "realism": args.realism} if name == "platform" else {}
    return Setup(
        base=options.scenario_from(args), out=Path(args.out), realism=realism_from(args),
        backend=options.backend_choice(args) if "controller" in args else BackendChoice(),
        compensation=_observer_gain(args), observer_gain=args.observer_gain, push_force=args.push_force, given=given,
        options=platform, progress=not args.no_progress, watch=watch_from(args) if "viewer" in args else None,
    )


def cmd_experiment(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run the experiment the command (of ``parser``) names, print its report; exit 3 if the safety layer stopped a
    run."""
    name = getattr(args, "scenario", "table")
    outcome = EXPERIMENTS[name](setup_from(args, name, parser))
    print(outcome.report)
    return stop_exit_code(outcome.runs)


def add_run_command(sub) -> None:
    run = sub.add_parser("run", help="run a scenario in MuJoCo and write metrics, log and plots")
    run.add_argument("scenario", choices=[n for n in EXPERIMENTS if n != "table"], help="experiment name")
    run.add_argument("--out", type=output_dir, required=True, help="output directory")
    options.add_scenario_options(run)
    options.add_controller_options(run)
    add_experiment_options(run)
    g = run.add_argument_group("platform (three arms: endoscope, left and right instrument)")
    g.add_argument("--d-min", type=number(0, 0.1, low_open=True), default=0.015,
                   help="instrument shaft clearance [m] (default 0.015)")
    g.add_argument("--no-clearance", action="store_true", help="run without the clearance bound only")
    g.add_argument("--no-compare", action="store_true", help="do not also run without the clearance bound")
    g.add_argument("--pan", type=number(0, 0.1), default=0.0,
                   help="endoscope pan amplitude along x [m] (default 0: hold)")
    g.add_argument("--realism", action="store_true",
                   help="controller model masses +10 %%, encoder noise, filtered velocity, one period of delay, "
                        "rate limit (rcmqp.sim.sensing.FR3_SENSING)")
    g.add_argument("--robots", type=names(list(ARMS), 3), default=["panda"] * 3, metavar="E,L,R",
                   help="catalog arms of endoscope, left, right (default panda,panda,panda; from "
                        + ", ".join(ARMS) + ")")
    g = run.add_argument_group("watching the run")
    g.add_argument("--viewer", action="store_true", help="show the run live in MuJoCo's viewer (needs a display)")
    g.add_argument("--video", type=new_file(".mp4"), metavar="FILE.mp4", default=None,
                   help="record the run to a 30 fps video (headless: OSMesa or EGL, see MUJOCO_GL); "
                        "experiments write FILE_<case>.mp4 per case")
    g.add_argument("--camera", choices=list(CAMERAS), default="overview", help="video camera (default overview)")
    run.set_defaults(func=partial(cmd_experiment, parser=run))


def add_table_command(sub) -> None:
    table = sub.add_parser("table", help="run cases a–d with realism and write the paper's Table I")
    table.add_argument("--out", type=output_dir, required=True, help="output directory")
    options.add_scenario_options(table)
    add_experiment_options(table)
    table.set_defaults(func=partial(cmd_experiment, parser=table))


def compare(scenario: SpiralScenario, controllers: list[str], out: Path, progress: bool = True) -> dict:
    """Run each controller on ``scenario`` (same gains for all) and write ``comparison.json``, ``comparison.md``
    (with notes on warnings and stops) and ``comparison.png`` into ``out`` (plus each run's own folder)."""
    results: dict[str, dict] = {}
    for name in controllers:
        run = replace(scenario, residual=entry(name).residual)
        results[name] = run_and_write(run, out / name, make_backend(name), progress, name=name)
    write_json(out / "comparison.json", results)
    (out / "comparison.md").write_text(metrics_table(results) + notes_md(results))
    logs = {name: dict(np.load(out / name / "log.npz")) for name in results}
    plot_overlay(logs, out / "comparison.png", f"spiral α={scenario.alpha}", torques=True)
    return results


def cmd_compare(args: argparse.Namespace) -> int:
    out = Path(args.out)
    results = compare(options.scenario_from(args), args.controllers, out, not args.no_progress)
    print((out / "comparison.md").read_text())
    return stop_exit_code(results) if results else 1


def add_compare_command(sub) -> None:
    cmp = sub.add_parser("compare", help="run several controllers on one scenario and compare them")
    cmp.add_argument("scenario", choices=["spiral"], help="scenario name")
    cmp.add_argument("--controllers", type=names(CONTROLLERS), default=["P", "Z", "UK"],
                     help="comma-separated, from " + ", ".join(CONTROLLERS))
    cmp.add_argument("--out", type=output_dir, required=True, help="output directory")
    options.add_scenario_options(cmp)
    cmp.set_defaults(func=cmd_compare)
