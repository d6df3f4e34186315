"""Worst-case step time of every QP backend on infeasible steps.

Method: a 3 s spiral is simulated with the closed form; its states (q, q̇, t) are replayed through
each QP backend with the torque box scaled to 0.018 of the FR3's and ``hard_first=True``, so that
every step first meets an all-hard QP that has no solution (the variant "infeasible" of
docs/bench.md). Per step the backend's ``solve`` is timed; reported are median, p99 and max [µs]
over all steps (on every one of them the all-hard QP is infeasible), the same over the steps on
which some stage failed (a solve was spent on a stage that found no answer), and the status
counts. Each backend runs twice: with the default sticky stage choice (the hard stage is skipped
after it failed, ``QPSettings.sticky``) and with ``sticky=False``, where every step pays for the
failing hard stage first: that row is the cost of detecting infeasibility. The first step of a
run (the backend builds its solver objects then) is left out of the statistics and reported as
``first_step_us``.

Usage: ``python benchmarks/qp_infeasible.py [--steps 1500] [--backends proxsuite,daqp,...]
[--mode weighted|cascade] [--sticky both|on|off]``.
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

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.registry import available_solvers, make_backend

DEFAULT = ("proxsuite", "daqp", "quadprog", "piqp", "proxqp", "osqp", "clarabel", "casadi:qpoases", "casadi:daqp")


def _stats(t: np.ndarray) -> tuple[float, float, float]:
    """Median, p99 and max of ``t`` [µs] (NaN if empty)."""
    if t.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(np.median(t)), float(np.percentile(t, 99)), float(t.max())


def replay(
    name: str, scenario: SpiralScenario, states: dict, scale: float, steps: int, mode: str = "weighted",
    sticky: bool = True,
) -> dict:
    """Time ``steps`` replayed states through backend ``name`` (a ``--solver`` name) [µs]."""
    robot = scenario.robot()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        backend = make_backend(
            "qp", solver=name, robot=robot, torque_limit_scale=scale, hard_first=True, mode=mode, sticky=sticky
        )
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
    first = float(times[0])
    times, failed = times[1:], failed[1:]
    med, p99, mx = _stats(times)
    f_med, f_p99, f_max = _stats(times[failed])
    return {
        "steps": steps,
        "mode": mode,
        "sticky": sticky,
        "first_step_us": first,
        "steps_with_failed_stage": int(failed.sum()),
        "median_us": med,
        "p99_us": p99,
        "max_us": mx,
        "steps_over_1ms": int((times > 1000.0).sum()),
        "failed_stage_median_us": f_med,
        "failed_stage_p99_us": f_p99,
        "failed_stage_max_us": f_max,
        "status_counts": dict(Counter(status)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1500, help="replayed steps per backend (default 1500)")
    parser.add_argument("--scale", type=float, default=0.018, help="torque-limit scale (default 0.018)")
    parser.add_argument("--backends", default=",".join(DEFAULT), help="comma-separated --solver names")
    parser.add_argument("--mode", default="weighted", choices=("weighted", "cascade"), help="QP mode")
    parser.add_argument("--sticky", default="both", choices=("both", "on", "off"), help="sticky stage choice")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    scenario = SpiralScenario(duration=max(2.0, args.steps * 1e-3))
    arrays, _ = simulate(scenario, ClosedForm(), progress=False)
    installed = set(available_solvers()["qpsolvers"]) | {f"casadi:{p}" for p in available_solvers()["casadi"]}
    installed.add("proxsuite")
    variants = {"both": (True, False), "on": (True,), "off": (False,)}[args.sticky]
    results = {}
    print("| backend | sticky | steps 2.. median / p99 / max [µs] | steps > 1 ms | failed-stage steps | "
          "failed-stage median / p99 / max [µs] | first step [µs] | statuses |")
    print("|---|---|---|---|---|---|---|---|")
    for name in [b.strip() for b in args.backends.split(",") if b.strip()]:
        if name not in installed:
            continue
        for sticky in variants:
            r = replay(name, replace(scenario), arrays, args.scale, args.steps, args.mode, sticky)
            results[f"{name}{'' if sticky else ' (no sticky)'}"] = r
            print(f"| {name} | {'on' if sticky else 'off'} | {r['median_us']:.0f} / {r['p99_us']:.0f} / "
                  f"{r['max_us']:.0f} | {r['steps_over_1ms']} | {r['steps_with_failed_stage']}/{r['steps'] - 1} | "
                  f"{r['failed_stage_median_us']:.0f} / {r['failed_stage_p99_us']:.0f} / "
                  f"{r['failed_stage_max_us']:.0f} | {r['first_step_us']:.0f} | {r['status_counts']} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
