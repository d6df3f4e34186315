"""``rcmqp run platform --out DIR``: the three-arm platform (endoscope + two instruments)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from rcmqp.app.controllers import make_controller_backend
from rcmqp.app.platform import PlatformScenario, run_platform
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.catalog import ARMS
from rcmqp.sim.sensing import FR3_SENSING
from rcmqp.solvers.registry import make_backend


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


def cmd_platform(args: argparse.Namespace) -> int:
    robots = tuple(r.strip() for r in args.robots.split(","))
    unknown = [r for r in robots if r not in ARMS]
    if len(robots) != 3 or unknown:
        raise InvalidInputError(f"--robots needs three arms of {', '.join(ARMS)}, got {args.robots!r}")
    scenario = PlatformScenario(
        robots=robots, duration=args.duration, clearance=not args.no_clearance, d_min=args.d_min, pan=args.pan,
        kp_rcm=args.kp_rcm, kp_tip=args.kp_tip, kp_null=args.kp_null, tissue_stiffness=args.tissue_stiffness,
        tissue_damping=args.tissue_damping, tool_mass=args.tool_mass,
        mass_scale=1.1 if args.realism else 1.0, sensing=FR3_SENSING if args.realism else None,
    )
    platform = scenario.platform()

    def backend():
        if args.backend == "qp" and args.controller == "P":
            # not paced: no per-step wall-time budget (its fallback, which gives up the tasks, would
            # drop the clearance whenever the machine is slow, so results would depend on the load)
            return make_backend("qp", solver=args.solver or "proxsuite", robot=platform,
                                torque_limit_scale=args.torque_limit_scale, time_budget=0.0)
        return make_controller_backend(args.controller, args.backend, args.solver, platform,
                                       args.torque_limit_scale)[0]

    chosen = backend()
    if scenario.clearance and not chosen.capabilities.inequality_rows:
        print(f"note: backend {chosen.name} takes no inequality rows: running without the clearance bound")
        scenario = replace(scenario, clearance=False)

    results = run_platform(scenario, backend, args.out, not args.no_progress, compare_without=not args.no_compare)
    print((Path(args.out) / "summary.md").read_text())
    print(f"wrote {Path(args.out) / 'summary.md'}, summary.json and per run log.npz, metrics.json, one plot per arm "
          f"({', '.join(results)})")
    return 0
