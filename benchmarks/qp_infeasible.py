"""Worst-case step time of every QP backend on infeasible steps (issue 3).

Method: a 3 s spiral is simulated with the closed form; its states (q, q̇, t) are replayed through
each QP backend with the torque box scaled to 0.018 of the FR3's and ``hard_first=True``, so that
every step first meets an all-hard QP that has no solution (the variant "infeasible" of
docs/bench.md). Per step the backend's ``solve`` is timed; reported are median, p99 and max [µs]
over the steps on which some stage failed, and the status counts.

Usage: ``python benchmarks/qp_infeasible.py [--steps 1500] [--backends proxsuite,daqp,...]``.
Not a test: the numbers depend on the machine (see docs/bench.md for the conditions).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections import Counter
from dataclasses import replace

import numpy as np

from rcmqp.run import simulate
from rcmqp.scenario import SpiralScenario
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.registry import available_solvers, make_backend

DEFAULT = ("proxsuite", "daqp", "quadprog", "piqp", "proxqp", "osqp", "clarabel", "casadi:qpoases", "casadi:daqp")


def replay(name: str, scenario: SpiralScenario, states: dict, scale: float, steps: int) -> dict:
    """Time ``steps`` replayed states through backend ``name`` (a ``--solver`` name) [µs]."""
    robot = scenario.robot()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        backend = make_backend("qp", solver=name, robot=robot, torque_limit_scale=scale, hard_first=True)
        controller, _ = scenario.build(backend)
        terms, stack = controller.terms, controller.stack
        times, failed, status = np.zeros(steps), np.zeros(steps, dtype=bool), []
        clock = time.perf_counter
        for k in range(steps):
            terms.update(states["q"][k], states["dq"][k], float(states["t"][k]))
            problem = stack.evaluate(terms)
            a = clock()
            tau = backend.solve(problem)
            times[k] = (clock() - a) * 1e6
            assert np.all(np.isfinite(tau))
            failed[k] = any(not ok for _, ok in backend.stage_log)
            status.append(backend.status)
    t = times[failed] if failed.any() else times
    return {
        "steps": steps,
        "steps_with_failed_stage": int(failed.sum()),
        "median_us": float(np.median(t)),
        "p99_us": float(np.percentile(t, 99)),
        "max_us": float(t.max()),
        "status_counts": dict(Counter(status)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1500, help="replayed steps per backend (default 1500)")
    parser.add_argument("--scale", type=float, default=0.018, help="torque-limit scale (default 0.018)")
    parser.add_argument("--backends", default=",".join(DEFAULT), help="comma-separated --solver names")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    scenario = SpiralScenario(duration=max(2.0, args.steps * 1e-3))
    arrays, _ = simulate(scenario, ClosedForm(), progress=False)
    installed = set(available_solvers()["qpsolvers"]) | {f"casadi:{p}" for p in available_solvers()["casadi"]}
    installed.add("proxsuite")
    results = {}
    print("| backend | failed-stage steps | median [µs] | p99 [µs] | max [µs] | statuses |")
    print("|---|---|---|---|---|---|")
    for name in [b.strip() for b in args.backends.split(",") if b.strip()]:
        if name not in installed:
            continue
        r = replay(name, replace(scenario), arrays, args.scale, args.steps)
        results[name] = r
        print(f"| {name} | {r['steps_with_failed_stage']}/{r['steps']} | {r['median_us']:.0f} | {r['p99_us']:.0f} | "
              f"{r['max_us']:.0f} | {r['status_counts']} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
