"""The compiled step where limits bind and where they don't, as ratios to T0 (pinocchio ``computeAllTerms`` alone, in
a tight loop on the same states before and after the replays; the T0 timed right before each step as a second
figure): the paper's spiral states (limits free), the tightened spiral's states (its torque box, x0.28) and those
states with the box at x0.18 (every step binds); then where a compiled QP step's time goes, part by part. Where the
QP solves, its statuses and torques are compared with the numpy weighted QP on the same states.

Usage: ``python benchmarks/qp_binding.py [--steps 2000] [--repeat 3]``. Not a test: the numbers depend on the machine
and its load (compare the ratios of one run).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from rcmqp import Controller
from rcmqp.app.experiments.base import BackendChoice
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.bench.suite import States, bracketed, summary, time_steps
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.qp.casadi_backend import CasadiBackend


def states(steps: int, backend: str, solver: str | None, scale: float | None):
    """The scenario, robot and the states of a 2 s spiral run (``rcmqp run spiral --duration 2 --backend ...
    [--torque-limit-scale]``)."""
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    choice = BackendChoice(backend, solver, scale)
    arrays, _ = simulate(replace(scenario, residual=choice.residual), choice.build(robot), progress=False)
    return scenario, robot, States.of(arrays, 0, steps)


def replays(scenario, robot, st: States, backend, repeat: int) -> list:
    """``repeat`` replays of ``st`` through the loop's call, each from a reset."""
    ctrl = Controller(robot, scenario.stack(robot), backend)
    out = []
    for _ in range(repeat):
        ctrl.reset(scenario.q0)
        out.append(time_steps(ctrl, st))
    return out


class Parts:
    """Wraps the calls of a compiled QP step and sums each part's time [s] and calls; the rest is Python glue."""

    def __init__(self, backend: CompiledQP) -> None:
        self.spent: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        compiled = backend._compiled
        compiled._terms = self.wrap(compiled._terms, "pinocchio computeAllTerms")
        compiled.call = self.wrap(compiled.call, "data Function (rows, QP data, M⁻¹)")
        for stage in backend._qp.stages.values():
            if stage.daqp is not None:
                stage.daqp.solve = self.wrap(stage.daqp.solve, "daqp (data refresh, working set, solve)")
            stage.checker.call = self.wrap(stage.checker.call, "KKT check")

    def wrap(self, call, part: str):
        self.spent.setdefault(part, 0.0)
        self.calls.setdefault(part, 0)

        def timed(*args):
            start = time.perf_counter()
            out = call(*args)
            self.spent[part] += time.perf_counter() - start
            self.calls[part] += 1
            return out
        return timed


def parts(scenario, robot, st: States, make) -> tuple[dict, float]:
    """Each part's mean time per step [µs] and calls per step on a second replay of ``st`` (the first sets the
    solvers up; the timers' own cost goes to the glue), and the mean step [µs]."""
    backend = make()
    ctrl = Controller(robot, scenario.stack(robot), backend)
    ctrl.reset(scenario.q0)
    time_steps(ctrl, st)
    timer = Parts(backend)
    ctrl.reset(scenario.q0)
    step = np.mean(time_steps(ctrl, st).step)
    return {k: (1e6 * v / len(st), timer.calls[k] / len(st)) for k, v in timer.spent.items()}, float(step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3, help="replays per case (for the best p99)")
    args = parser.parse_args()
    paper = states(args.steps, "closed-form", None, None)
    tightened = states(args.steps, "qp", "daqp", 0.28)
    robot = paper[1]
    cases = [("spiral, closed form compiled", paper, CompiledClosedForm),
             ("spiral, QP compiled (limits free)", paper, lambda: CompiledQP("daqp", limits=robot.limits))]
    for scale in (0.28, 0.18):
        limits = robot.limits.scaled_torque(scale)
        cases.append((f"tightened states, box x{scale}, QP compiled", tightened,
                      lambda limits=limits: CompiledQP("daqp", limits=limits)))
        cases.append((f"tightened states, box x{scale}, QP numpy", tightened,
                      lambda limits=limits: CasadiBackend("daqp", limits=limits, sticky=False)))
    runs, t0 = bracketed(robot.model, [paper[2], tightened[2]], lambda: [
        replays(*st, make(), 1 if "numpy" in name else args.repeat) for name, st, make in cases])
    print(f"T0 = {t0['us']:.2f} µs: computeAllTerms alone (tight loop on the replayed states: "
          f"{t0['before_us']:.2f} before the replays, {t0['after_us']:.2f} after)")
    results = {}
    for (name, _, _), run in zip(cases, runs, strict=True):
        r = results[name] = summary(run, t0["us"]) | {"first": run[0]}
        print(f"{name}: median {r['median_over_T0']:.2f}·T0, p99 {r['p99_over_T0']:.2f}·T0, best p99 "
              f"{r['best_p99_over_T0']:.2f}·T0 ({r['median_us']:.1f} µs); against the T0 next to each step "
              f"({r['T0_next_us']:.2f} µs) median {r['median_over_T0_next']:.2f}; status {r['status_counts']}")
    for scale in (0.28, 0.18):
        c, n = (results[f"tightened states, box x{scale}, QP {kind}"]["first"] for kind in ("compiled", "numpy"))
        same = np.mean([a == b for a, b in zip(c.status, n.status, strict=True)])
        diff = np.abs(c.tau - n.tau).max(axis=1) / np.maximum(1.0, np.abs(n.tau).max(axis=1))
        print(f"box x{scale}: compiled vs numpy weighted QP: statuses equal on {same:.1%} of steps, "
              f"command difference (relative) median {np.median(diff):.1e}, max {diff.max():.1e}")
    for name, st, make in cases:
        if "compiled" in name and "QP" in name:
            spent, step = parts(*st[:2], st[2], make)
            print(f"{name}, where a step's time goes (mean over the steps, one replay with each part timed):")
            for part, (us, calls) in spent.items():
                print(f"  {part:48s} {us:6.2f} µs  {us / t0['us']:.2f}·T0  ({calls:.2f} calls)")
            glue = step - sum(us for us, _ in spent.values())
            print(f"  {'Python glue (and the timers)':48s} {glue:6.2f} µs  {glue / t0['us']:.2f}·T0")
            print(f"  {'the step':48s} {step:6.2f} µs  {step / t0['us']:.2f}·T0")


if __name__ == "__main__":
    main()
