"""Where the numpy closed-form step spends its time, piece by piece, in units of T0.

Method: the spiral (α = 0.5) is simulated for ``--duration`` seconds with the closed form; one
state from its second half is then evaluated over and over, for the paper's stack (RCM; tip;
posture) and the 4-level one of the benchmark (RCM; tip; elbow height; posture). The pieces of
the step are the model terms (:meth:`ModelTerms.update`), each task's rows
(:meth:`RowTask.evaluate`), each level's projection (:func:`project_level`), the posture torque,
the whole :meth:`TaskStack.evaluate` and :meth:`ClosedForm.solve`. Each piece is called once
right after one ``pin.computeAllTerms`` (T0) on the same state, ``--rounds`` times; the table
gives the median time per call [µs] and its ratio to the median of the T0s timed right before
it. Use the ratios to compare the pieces: the whole step comes out 10-20 % above the
benchmark's ratio (``rcmqp bench``, which replays many states in its own loop), since T0 is
sensitive to what ran before it. Blocks of repeated calls would run the small pieces from warm
caches and make them look cheaper than inside a step. For exact before/after comparisons on a
shared machine count instructions instead (deterministic), e.g. under ``valgrind --tool=callgrind``.

Usage: ``python benchmarks/numpy_step_pieces.py [--rounds 2000]``. Not a test.
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import replace

import numpy as np
import pinocchio as pin

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.bench.suite import four_level_stack
from rcmqp.formulation.levels import project_level
from rcmqp.formulation.ops import NUMPY
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm


def pieces(controller: Controller, q: np.ndarray, dq: np.ndarray, t: float) -> dict:
    """Name -> zero-argument callable, for each piece of the step at (q, q̇, t)."""
    terms, stack, backend = controller.terms, controller.stack, controller.backend
    terms.update(q, dq, t)
    out = {"ModelTerms.update": lambda: terms.update(q, dq, t)}
    for task in stack.row_tasks:
        out[f"{task.name} rows"] = lambda task=task: task.evaluate(terms, NUMPY)
    free, minv = terms.Minv, terms.Minv
    last = len(stack.levels) - 1
    for i, level in enumerate(stack.levels):
        rows = level[0].evaluate(terms, NUMPY)[0]
        args = (NUMPY, minv, free, rows.jacobian, rows.acc_ff, rows.pd_force)
        out[f"level {i + 1} projection"] = lambda args=args, i=i: project_level(*args, last=i == last)
        free = project_level(*args)[1]
    if stack.posture is not None:
        out["posture torque"] = lambda: stack.posture.torque(terms)
    problem = stack.evaluate(terms)
    out["(TaskStack.evaluate, all of the above but update)"] = lambda: stack.evaluate(terms)
    out["ClosedForm.solve"] = lambda: backend.solve(problem)
    out["(step: update + evaluate + solve)"] = lambda: backend.solve(stack.evaluate(terms.update(q, dq, t) or terms))
    return out


def time_pieces(model: pin.Model, q: np.ndarray, dq: np.ndarray, named: dict, rounds: int) -> dict:
    """Name -> (median time per call [µs], its ratio to the median T0 timed right before it)."""
    data, clock = model.createData(), time.perf_counter
    times = {name: np.zeros((rounds, 2)) for name in named}
    gc.collect()
    for k in range(rounds):
        for name, fn in named.items():
            start = clock()
            pin.computeAllTerms(model, data, q, dq)
            middle = clock()
            fn()
            times[name][k] = (middle - start, clock() - middle)
    out = {}
    for name, v in times.items():
        t0, piece = np.median(v, axis=0) * 1e6
        out[name] = (piece, piece / t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000)
    parser.add_argument("--duration", type=float, default=3.0, help="simulated spiral [s]")
    args = parser.parse_args()
    scenario = SpiralScenario(duration=20.0)
    arrays, _ = simulate(replace(scenario, duration=args.duration), ClosedForm(), progress=False)
    k = len(arrays["t"]) * 3 // 4
    q, dq, t = arrays["q"][k], arrays["dq"][k], float(arrays["t"][k])
    robot = scenario.robot()
    for label, stack in (("paper (2 levels)", scenario.stack(robot)), ("4 levels", four_level_stack(robot, scenario))):
        controller = Controller(robot, stack, ClosedForm())
        controller.reset(scenario.q0)
        medians = time_pieces(robot.model, q, dq, pieces(controller, q, dq, t), args.rounds)
        print(f"\n{label} at t = {t:.3f} s\n\n| piece | median [µs] | ×T0 |\n|---|---|---|")
        for name, (us, ratio) in medians.items():
            print(f"| {name} | {us:.2f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
