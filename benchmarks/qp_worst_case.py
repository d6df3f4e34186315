"""Worst single control step of each QP backend over fuzzed states.

Method: for each backend one controller runs on a stack whose references are re-read each step
(RCM at a moving trocar, tip at a moving target, posture), and is fed states from four families,
``--states`` each, in a fixed random order (seeded):

- ``nominal``: q uniform inside the limits (0.2 rad margin), q̇ ~ N(0, 0.3) rad/s, trocar on the
  shaft, tip target within 1 cm;
- ``near-singular``: the trocar at 1-3 mm from the tool tip (the RCM rows nearly parallel to the
  tip rows: the levels' Λ⁻¹ ill-conditioned);
- ``infeasible``: torque limits x0.05 and a tip target 1 m away;
- ``fast``: q̇ uniform in ±10 rad/s (far beyond the velocity limits).

The previous command (the rate bound's centre) is the state's closed-form command ± 0.5 N m. Per
step only ``backend.solve(problem)`` is timed (the model terms and task rows are evaluated
before, as the controller does; a compiled backend, ``compiled:daqp``, evaluates whole steps and
is timed with its model terms and rows), with the backend's default settings (a work cap of
iterations per stage: the same steps end in the fallback on any machine).
The first ``--warmup`` steps of a backend (its solver objects
are built then) are left out. With ``--repeats R`` every backend runs the same states R times
(fresh solver objects each time, so the same work per step): a step's time is then its least over
the runs that took the step's most common path (status and stages), i.e. the work the step needs
without the interruptions of a shared machine, which only ever add (a preempted thread, a page
fault, a busy sibling core). Reported per backend and family: median, p99 and max wall time [µs],
p99 and max CPU time of the calling thread [µs] (``time.thread_time``: what the step costs without
the waits of a loaded machine, where the wall-clock maximum is set by the scheduler), and the
steps that ended in the fallback, and for proxsuite the most iterations of a last stage. Targets:
max ≤ 1 ms for daqp, ≤ 2 ms for the others.

Usage: ``python benchmarks/qp_worst_case.py [--states 300] [--repeats 3] [--backends daqp,proxsuite,...]
[--json out.json]``.
Not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections import Counter

import numpy as np

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.registry import available_solvers, make_backend

DEFAULT = ("daqp", "proxsuite", "quadprog", "casadi:qpoases", "casadi:daqp", "compiled:daqp", "piqp", "proxqp", "osqp",
           "clarabel")
FAMILIES = ("nominal", "near-singular", "infeasible", "fast")


class Moving:
    """A point trajectory whose position is set from outside (at rest) [m]."""

    def __init__(self) -> None:
        self.p = np.zeros(3)

    def __call__(self, t: float):
        return self.p, np.zeros(3), np.zeros(3)


def fuzzed_states(robot: RobotModel, count: int, seed: int = 0) -> list[tuple]:
    """(family, q, q̇, trocar, target) for ``count`` states of each family, shuffled."""
    from rcmqp.model.terms import ModelTerms

    rng = np.random.default_rng(seed)
    terms = ModelTerms(robot)
    ref_id, tip_id = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    lim = robot.limits
    out = []
    for family in FAMILIES:
        for _ in range(count):
            q = rng.uniform(lim.q_min + 0.2, lim.q_max - 0.2)
            dq = rng.uniform(-10.0, 10.0, robot.n) if family == "fast" else rng.normal(0.0, 0.3, robot.n)
            terms.update(q, dq, 0.0)
            ref, tip = terms.frame(ref_id), terms.frame(tip_id).position
            axis = ref.position - tip
            near = family == "near-singular"
            share = rng.uniform(1e-3, 3e-3) / np.linalg.norm(axis) if near else rng.uniform(0.2, 0.8)
            trocar = tip + share * axis + ref.rotation[:, :2] @ rng.uniform(-2e-3, 2e-3, 2)
            target = tip + (np.array([1.0, 0.0, 0.0]) if family == "infeasible" else rng.uniform(-0.01, 0.01, 3))
            out.append((family, q, dq, trocar, target))
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def run(solver: str, robot: RobotModel, states: list[tuple], warmup: int, repeats: int = 1) -> dict:
    """Time ``backend.solve`` on every state [µs], per family; with ``repeats`` > 1 each step's
    time is its least over that many runs of the same states (see the module docstring)."""
    trocar, target = Moving(), Moving()
    stack = TaskStack([RCM(trocar), TipTracking(target), NullSpaceImpedance()])
    walls, cpus, paths, fam, iters = [], [], [], [], Counter()
    for scale in (1.0, 0.05):
        picked = [s for s in states if (s[0] == "infeasible") == (scale < 1.0)]
        if len(picked) <= warmup:
            continue
        fam += [s[0] for s in picked[warmup:]]
        runs = [_timed_run(solver, robot, stack, trocar, target, picked, scale, warmup, iters) for _ in range(repeats)]
        walls.append(np.array([r[0] for r in runs]))
        cpus.append(np.array([r[1] for r in runs]))
        paths += [list(p) for p in zip(*(r[2] for r in runs), strict=True)]
    wall, cpu = np.hstack(walls), np.hstack(cpus)  # (repeats, steps)
    # per step: the path (status and stages) most runs took, and the least time among those runs
    least_wall, least_cpu, fell_back = np.empty(len(paths)), np.empty(len(paths)), np.zeros(len(paths), bool)
    for k, step_paths in enumerate(paths):
        common = Counter(step_paths).most_common(1)[0][0]
        same = [i for i, p in enumerate(step_paths) if p == common]
        least_wall[k], least_cpu[k] = wall[same, k].min(), cpu[same, k].min()
        fell_back[k] = common[0].startswith("fallback")
    fam_arr, results = np.array(fam), {}
    for family in set(fam):
        pick = fam_arr == family
        t, c = least_wall[pick], least_cpu[pick]
        results[family] = {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                           "max_us": float(t.max()), "cpu_median_us": float(np.median(c)),
                           "cpu_p99_us": float(np.percentile(c, 99)), "cpu_max_us": float(c.max()),
                           "steps": int(t.size), "fallback_steps": int(fell_back[pick].sum()),
                           "max_solver_iterations": iters[family]}
    return results


def _timed_run(solver, robot, stack, trocar, target, picked, scale, warmup, iters) -> tuple[list, list, list]:
    """One run of a fresh backend over ``picked``: wall and CPU times [µs] and paths of the steps
    after the warm-up."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        backend = make_backend("qp", solver=solver, robot=robot, torque_limit_scale=scale)
        controller = Controller(robot, stack, backend)
    controller.reset(picked[0][1], check_trocar=False)  # the trocar moves per state
    terms, compiled = controller.terms, backend.capabilities.compiled
    times, cpus, paths = [], [], []
    reference = ClosedForm()
    rng = np.random.default_rng(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k, (family, q, dq, p_c, p_t) in enumerate(picked):
            trocar.p, target.p = p_c, p_t
            terms.update(q, dq, 0.0)
            problem = stack.evaluate(terms)
            # the previous command: this state's closed-form command ± 0.5 N m (a running loop
            # whose rate bound is near, but not at, what the step needs)
            backend.command_prev = reference.solve(problem) - problem.g + rng.uniform(-0.5, 0.5, robot.n)
            start, start_cpu = time.perf_counter(), time.thread_time()
            if compiled:  # evaluates whole steps: timed with its model terms and rows (stricter)
                tau = backend.step(terms, stack, q, dq, 0.0)
            else:
                tau = backend.solve(problem)
            elapsed, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
            assert np.all(np.isfinite(tau))
            if k >= warmup:
                times.append(elapsed * 1e6)
                cpus.append(cpu * 1e6)
                paths.append((backend.status, tuple(getattr(backend, "stage_log", ()))))
                iters[family] = max(iters[family], getattr(backend, "iterations", 0))
    return times, cpus, paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=300, help="states per family")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs of the same states per backend; a step's time is its least over them")
    parser.add_argument("--backends", default=",".join(DEFAULT))
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    robot = RobotModel.panda()
    solvers = available_solvers()
    installed = (set(solvers["qpsolvers"]) | {"proxsuite"} | {f"casadi:{p}" for p in solvers["casadi"]}
                 | {f"compiled:{p}" for p in ("daqp", "qpoases") if p in solvers["casadi"]})
    states = fuzzed_states(robot, args.states)
    out = {}
    print(f"{'backend':16s} {'family':14s} {'median µs':>10s} {'p99 µs':>9s} {'max µs':>9s} {'cpu p99':>8s} "
          f"{'cpu max':>8s} {'fallback':>8s} {'iter':>5s}")
    for name in args.backends.split(","):
        if name not in installed:
            print(f"{name}: not installed, skipped")
            continue
        out[name] = run(name, robot, states, args.warmup, args.repeats)
        for family in FAMILIES:
            r = out[name][family]
            print(f"{name:16s} {family:14s} {r['median_us']:10.0f} {r['p99_us']:9.0f} {r['max_us']:9.0f} "
                  f"{r['cpu_p99_us']:8.0f} {r['cpu_max_us']:8.0f} {r['fallback_steps']:8d} "
                  f"{r['max_solver_iterations']:5d}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
