"""Options of ``rcmqp run platform``: the three-arm platform (endoscope + two instruments)."""

from __future__ import annotations

import argparse

from rcmqp.cli.types import names, number
from rcmqp.model.catalog import ARMS


def add_platform_options(p: argparse.ArgumentParser) -> None:
    """Options of ``rcmqp run platform`` (ignored by the other scenarios)."""
    g = p.add_argument_group("platform (three arms: endoscope, left and right instrument)")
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


def platform_options(args: argparse.Namespace) -> dict:
    """The platform experiment's ``Setup.options`` from the command line."""
    return {"robots": tuple(args.robots), "clearance": not args.no_clearance, "d_min": args.d_min, "pan": args.pan,
            "compare": not args.no_compare, "realism": args.realism}
