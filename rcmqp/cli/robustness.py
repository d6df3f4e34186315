"""``rcmqp robustness --out DIR``: the robustness grid (see :mod:`rcmqp.app.robustness`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rcmqp.app import robustness
from rcmqp.app.experiments import CASE_ALPHA
from rcmqp.cli.options import add_robot_file_options, arm_from
from rcmqp.cli.types import MAX_DURATION, names, number, numbers, output_dir


def add_robustness_command(sub) -> None:
    """Register ``rcmqp robustness`` on the CLI's subparsers."""
    p = sub.add_parser("robustness", help="run the spiral over a grid of delay, observer, noise, mass error and case")
    p.add_argument("--out", type=output_dir, required=True, help="output directory (robustness.json, robustness.png)")
    p.add_argument("--duration", type=number(0, MAX_DURATION, low_open=True), default=20.0,
                   help="spiral duration T per cell [s] (default 20; 5 runs the full grid in a few minutes on 2 cores)")
    p.add_argument("--jobs", type=number(1, 256, integer=True), default=None,
                   help="parallel processes (default: all cores)")
    p.add_argument("--delays", type=numbers(0, 100, integer=True, distinct=True), default=list(robustness.DELAYS),
                   help="command delays [periods] (default 0,1,2)")
    p.add_argument("--observer", type=names(robustness.OBSERVER_MODES), default=list(robustness.OBSERVERS),
                   help="observer modes: on = compensation; off = none, P-law on the delay-predicted state estimate; "
                        "raw = none, P-law on the sensing's filtered velocity (default off,on)")
    p.add_argument("--noises", type=numbers(0, 0.01, distinct=True), default=list(robustness.NOISES),
                   help="encoder noise std [rad] (default 0,5e-07,1e-05)")
    p.add_argument("--mass-errors", type=numbers(-1, 1, low_open=True, distinct=True),
                   default=list(robustness.MASS_ERRORS),
                   help="controller mass error, relative, in (-1, 1] (default -0.2,0,0.2)")
    p.add_argument("--cases", type=names(list(CASE_ALPHA)), default=list(robustness.CASES),
                   help="Table I cases: a = α 0.75 static trocar, d = α 0.25 moving trocar (default a,d)")
    add_robot_file_options(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=cmd_robustness)


def cmd_robustness(args: argparse.Namespace) -> int:
    cells = robustness.grid(cases=args.cases, delays=args.delays, observers=args.observer, noises=args.noises,
                            mass_errors=args.mass_errors)
    summary = robustness.run_grid(cells, args.duration, args.out, args.jobs, not args.no_progress, arm_from(args))
    unstable = summary["unstable_cells"]
    print(f"{summary['stable_cells']} of {len(cells)} cells stable ({robustness.CRITERION})")
    for name in unstable:
        cell = next(r for r in summary["cells"] if r["name"] == name)
        print(f"  unstable: {name}: {cell['stop_reason']} at {cell['stop_time_s']:.3f} s")
    print(f"wrote {Path(args.out) / 'robustness.json'} and robustness.png")
    return 0
