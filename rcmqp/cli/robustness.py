"""``rcmqp robustness --out DIR``: the robustness grid (see :mod:`rcmqp.app.robustness`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rcmqp.app import robustness
from rcmqp.exceptions import InvalidInputError
from rcmqp.io import prepare_out


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InvalidInputError(f"{option} must be comma-separated numbers, got {text!r}") from None


def _observers(text: str) -> list[str]:
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not values or any(v not in robustness.OBSERVER_MODES for v in values):
        raise InvalidInputError(f"--observer must be a comma-separated list of "
                                f"{', '.join(robustness.OBSERVER_MODES)}; got {text!r}")
    return values


def add_robustness_command(sub) -> None:
    """Register ``rcmqp robustness`` on the CLI's subparsers."""
    p = sub.add_parser("robustness", help="run the spiral over a grid of delay, observer, noise, mass error and case")
    p.add_argument("--out", required=True, help="output directory (robustness.json, robustness.png)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="spiral duration T per cell [s] (default 20; 5 runs the full grid in a few minutes on 2 cores)")
    p.add_argument("--jobs", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("--delays", default=",".join(map(str, robustness.DELAYS)),
                   help="command delays [periods] (default 0,1,2)")
    p.add_argument("--observer", default=",".join(robustness.OBSERVERS),
                   help="observer modes: on = compensation; off = none, P-law on the delay-predicted state estimate; "
                        "raw = none, P-law on the sensing's filtered velocity (default off,on)")
    p.add_argument("--noises", default=",".join(f"{n:g}" for n in robustness.NOISES),
                   help="encoder noise std [rad] (default 0,5e-07,1e-05)")
    p.add_argument("--mass-errors", default=",".join(f"{m:g}" for m in robustness.MASS_ERRORS),
                   help="controller mass error, relative (default -0.2,0,0.2)")
    p.add_argument("--cases", default=",".join(robustness.CASES),
                   help="Table I cases: a = α 0.75 static trocar, d = α 0.25 moving trocar (default a,d)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=cmd_robustness)


def cmd_robustness(args: argparse.Namespace) -> int:
    delays = _floats(args.delays, "--delays")
    cells = robustness.grid(
        cases=[c.strip() for c in args.cases.split(",") if c.strip()], delays=delays,
        observers=_observers(args.observer), noises=_floats(args.noises, "--noises"),
        mass_errors=_floats(args.mass_errors, "--mass-errors"),
    )
    out = prepare_out(args.out)
    summary = robustness.run_grid(cells, args.duration, out, args.jobs, not args.no_progress)
    unstable = summary["unstable_cells"]
    print(f"{summary['stable_cells']} of {len(cells)} cells stable ({robustness.CRITERION})")
    for name in unstable:
        cell = next(r for r in summary["cells"] if r["name"] == name)
        print(f"  unstable: {name}: {cell['stop_reason']} at {cell['stop_time_s']:.3f} s")
    print(f"wrote {Path(out) / 'robustness.json'} and robustness.png")
    return 0
