"""The compiled step where limits bind and where they don't, per step as a ratio to T0 (pinocchio
``computeAllTerms`` timed right before each step, one run): the paper's spiral states (limits free), the
tightened spiral's states (its torque box, x0.28) and those states with the box at x0.18 (every step binds).
Where the QP solves, its statuses and torques are compared with the numpy weighted QP on the same states.

Usage: ``python benchmarks/qp_binding.py [--steps 2000] [--repeat 3]``. Not a test: the numbers depend on the machine
and its load (compare the ratios of one run).
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import replace

import numpy as np
import pinocchio as pin

from rcmqp import Controller
from rcmqp.app.experiments.base import BackendChoice
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.qp.casadi_backend import CasadiBackend


def states(steps: int, backend: str, solver: str | None, scale: float | None):
    """q, dq, t of a 2 s spiral run (``rcmqp run spiral --duration 2 --backend ... [--torque-limit-scale]``)."""
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    choice = BackendChoice(backend, solver, scale)
    arrays, _ = simulate(replace(scenario, residual=choice.residual), choice.build(robot), progress=False)
    return scenario, robot, arrays["q"][:steps], arrays["dq"][:steps], arrays["t"][:steps]


class PartTimer:
    """Wraps a bound call and sums its time [s]."""

    def __init__(self, owner, attribute: str) -> None:
        self.call, self.spent = getattr(owner, attribute), 0.0
        setattr(owner, attribute, self)

    def __call__(self, *args):
        start = time.perf_counter()
        out = self.call(*args)
        self.spent += time.perf_counter() - start
        return out


def replay(scenario, robot, q, dq, t, backend, repeat: int = 1) -> dict:
    """Each state's step time over T0 (median, p99 of the first replay; best p99: of each state's fastest of
    ``repeat`` replays, each from a reset), the share of the solves and checks, the statuses and torques."""
    ctrl = Controller(robot, scenario.stack(robot), backend)
    data = robot.model.createData()
    step, t0, solve = (np.zeros((repeat, len(t) - 1)) for _ in range(3))
    statuses, torques = [], []
    solver = None
    gc.collect()
    gc.disable()
    try:
        for i in range(repeat):
            ctrl.reset(scenario.q0)
            ctrl.command(q[0], dq[0], float(t[0]))  # warm up
            conic = getattr(backend, "_qp", None)
            if solver is None and conic is not None:
                solver = PartTimer(conic, "solve")  # the stages' solves and checks
            for k in range(1, len(t)):
                a = time.perf_counter()
                pin.computeAllTerms(robot.model, data, q[k], dq[k])
                b = time.perf_counter()
                spent = solver.spent if solver else 0.0
                tau = ctrl.command(q[k], dq[k], float(t[k]), check=False)
                c = time.perf_counter()
                t0[i, k - 1], step[i, k - 1] = b - a, c - b
                solve[i, k - 1] = (solver.spent if solver else 0.0) - spent
                if i == 0:
                    torques.append(tau)
                    statuses.append(backend.status)
    finally:
        gc.enable()
    t0_med, t0_best = float(np.median(t0[0])), float(np.median(t0.min(axis=0)))
    kinds, counts = np.unique(statuses, return_counts=True)
    return {"T0_us": 1e6 * t0_med, "median": float(np.median(step[0])) / t0_med,
            "p99": float(np.percentile(step[0], 99)) / t0_med,
            "best_p99": float(np.percentile(step.min(axis=0), 99)) / t0_best,
            "solver_median": float(np.median(solve[0])) / t0_med,
            "status": dict(zip(kinds.tolist(), counts.tolist(), strict=True)), "statuses": statuses,
            "torques": np.array(torques)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3, help="replays per case (for the best p99)")
    args = parser.parse_args()
    paper = states(args.steps, "closed-form", None, None)
    tightened = states(args.steps, "qp", "daqp", 0.28)
    robot = paper[1]
    cases = [("spiral, closed form compiled", paper, lambda: CompiledClosedForm()),
             ("spiral, QP compiled (limits free)", paper, lambda: CompiledQP("daqp", limits=robot.limits))]
    for scale in (0.28, 0.18):
        limits = robot.limits.scaled_torque(scale)
        cases.append((f"tightened states, box x{scale}, QP compiled", tightened,
                      lambda limits=limits: CompiledQP("daqp", limits=limits)))
        cases.append((f"tightened states, box x{scale}, QP numpy", tightened,
                      lambda limits=limits: CasadiBackend("daqp", limits=limits, sticky=False)))
    results = {}
    for name, st, make in cases:
        r = results[name] = replay(*st, make(), repeat=1 if "numpy" in name else args.repeat)
        print(f"{name}: median {r['median']:.2f}·T0, p99 {r['p99']:.2f}·T0, best p99 {r['best_p99']:.2f}·T0 "
              f"(T0 {r['T0_us']:.2f} µs); "
              f"solve+check median {r['solver_median']:.2f}·T0; status {r['status']}")
    for scale in (0.28, 0.18):
        c, n = (results[f"tightened states, box x{scale}, QP {kind}"] for kind in ("compiled", "numpy"))
        same = np.mean([a == b for a, b in zip(c["statuses"], n["statuses"], strict=True)])
        diff = np.abs(c["torques"] - n["torques"]).max(axis=1) / np.maximum(1.0, np.abs(n["torques"]).max(axis=1))
        print(f"box x{scale}: compiled vs numpy weighted QP: statuses equal on {same:.1%} of steps, "
              f"torque difference (relative) median {np.median(diff):.1e}, max {diff.max():.1e}")


if __name__ == "__main__":
    main()
