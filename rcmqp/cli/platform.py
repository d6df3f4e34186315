"""Options of ``rcmqp run platform``: the three-arm platform (endoscope + two instruments)."""

from __future__ import annotations

import argparse

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.catalog import ARMS


def add_platform_options(p: argparse.ArgumentParser) -> None:
    """Options of ``rcmqp run platform`` (ignored by the other scenarios)."""
    g = p.add_argument_group("platform (three arms: endoscope, left and right instrument)")
    g.add_argument("--d-min", type=float, default=0.015, help="instrument shaft clearance [m] (default 0.015)")
    g.add_argument("--no-clearance", action="store_true", help="run without the clearance bound only")
    g.add_argument("--no-compare", action="store_true", help="do not also run without the clearance bound")
    g.add_argument("--pan", type=float, default=0.0, help="endoscope pan amplitude along x [m] (default 0: hold)")
    g.add_argument("--realism", action="store_true",
                   help="controller model masses +10 %%, encoder noise, filtered velocity, one period of delay, "
                        "rate limit (rcmqp.sim.sensing.FR3_SENSING)")
    g.add_argument("--robots", default="panda,panda,panda", metavar="E,L,R",
                   help="catalog arms of endoscope, left, right (default panda,panda,panda; from "
                        + ", ".join(ARMS) + ")")


def platform_options(args: argparse.Namespace) -> dict:
    """The platform experiment's ``Setup.options`` from the command line."""
    robots = tuple(r.strip() for r in args.robots.split(","))
    if len(robots) != 3 or any(r not in ARMS for r in robots):
        raise InvalidInputError(f"--robots needs three arms of {', '.join(ARMS)}, got {args.robots!r}")
    return {"robots": robots, "clearance": not args.no_clearance, "d_min": args.d_min, "pan": args.pan,
            "compare": not args.no_compare, "realism": args.realism}
