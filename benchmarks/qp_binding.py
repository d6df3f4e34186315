"""Where the compiled QP's time goes when limits bind: the tightened spiral's states replayed with the
torque box at several scales, per step as a ratio to T0 (pinocchio ``computeAllTerms`` timed right
before each step), with the share of steps that run a second (relaxed) solve and the time per part;
then the same steps' weighted QP (box x0.18) through daqp itself: cold, warm started from the previous
step's multipliers, a persistent ``daqp.Model`` (update + solve, its working set kept), and casadi's
daqp conic cold and given the previous multipliers.

Usage: ``python benchmarks/qp_binding.py [--steps 2000] [--scales 1,0.28,0.18]``.
Not a test: the numbers depend on the machine and its load (compare ratios of one run).
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import replace

import casadi as ca
import daqp
import numpy as np
import pinocchio as pin

from rcmqp import Controller
from rcmqp.app.experiments.base import BackendChoice
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.registry import make_backend


def tightened_states(steps: int):
    """q, dq, t of `rcmqp run spiral --duration 2 --torque-limit-scale 0.28 --backend qp --solver daqp`."""
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    choice = BackendChoice("qp", "daqp", 0.28)
    backend, residual = choice.build(robot), choice.residual
    arrays, _ = simulate(replace(scenario, residual=residual), backend, progress=False)
    return scenario, robot, arrays["q"][:steps], arrays["dq"][:steps], arrays["t"][:steps]


class PartTimer:
    """Wraps a bound call and sums its time per step [s]."""

    def __init__(self, owner, attribute: str) -> None:
        self.call, self.spent, self.calls = getattr(owner, attribute), 0.0, 0
        setattr(owner, attribute, self)

    def __call__(self, *args):
        start = time.perf_counter()
        out = self.call(*args)
        self.spent += time.perf_counter() - start
        self.calls += 1
        return out


def replay(scenario, robot, q, dq, t, scale: float) -> dict:
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(scale))
    ctrl = Controller(robot, scenario.stack(robot), backend)
    ctrl.reset(scenario.q0)
    ctrl.step(q[0], dq[0], float(t[0]))  # build and warm up
    conic = backend._qp
    solver, checker = PartTimer(conic.solver, "call"), PartTimer(conic.checker, "call")
    names, data_fn = PartTimer(conic, "relaxed_tasks"), PartTimer(backend.prepare(ctrl.terms), "evaluate")
    model_data = robot.model.createData()
    step, t0, solves, conic_time, check_time, names_time, data_time, statuses = [], [], [], [], [], [], [], []
    gc.collect()
    gc.disable()
    try:
        for k in range(1, len(t)):
            a = time.perf_counter()
            pin.computeAllTerms(robot.model, model_data, q[k], dq[k])
            b = time.perf_counter()
            calls, spent_s, spent_c = solver.calls, solver.spent, checker.spent
            spent_n, spent_d = names.spent, data_fn.spent
            ctrl.step(q[k], dq[k], float(t[k]))
            c = time.perf_counter()
            t0.append(b - a)
            step.append(c - b)
            solves.append(solver.calls - calls)
            conic_time.append(solver.spent - spent_s)
            check_time.append(checker.spent - spent_c)
            names_time.append(names.spent - spent_n)
            data_time.append(data_fn.spent - spent_d)
            statuses.append(backend.status)
    finally:
        gc.enable()
    t0_med = float(np.median(t0))
    step, solves = np.array(step), np.array(solves)
    kinds, counts = np.unique(statuses, return_counts=True)
    return {
        "scale": scale, "T0_us": t0_med * 1e6,
        "median_over_T0": float(np.median(step)) / t0_med, "p99_over_T0": float(np.percentile(step, 99)) / t0_med,
        "two_solve_share": float(np.mean(solves == 2)), "no_solve_share": float(np.mean(solves == 0)),
        "one_solve_median_over_T0": float(np.median(step[solves == 1])) / t0_med if np.any(solves == 1) else None,
        "two_solve_median_over_T0": float(np.median(step[solves == 2])) / t0_med if np.any(solves == 2) else None,
        "conic_per_solve_us": 1e6 * float(np.sum(conic_time)) / max(1, int(np.sum(solves))),
        "check_per_solve_us": 1e6 * float(np.sum(check_time)) / max(1, int(np.sum(solves))),
        "parts_median_over_T0": {part: float(np.median(v)) / t0_med for part, v in
                                 (("data Function", data_time), ("conic", conic_time), ("check", check_time),
                                  ("relaxed_tasks", names_time))},
        "status": dict(zip(kinds.tolist(), counts.tolist(), strict=True)),
    }


def weighted_qps(scenario, robot, q, dq, t, scale: float) -> list[tuple]:
    """The weighted stage's QP of each step (numpy QP, daqp) in daqp's form (H, f, A, bupper, blower, sense)."""
    backend = make_backend("qp", solver="daqp", limits=robot.limits.scaled_torque(scale))
    out, solve = [], backend._solve_qp

    def record(form, allowance):
        if form.stage == "weighted":
            upper = np.minimum(np.concatenate([form.ub, form.u, form.b]), 1e30)
            lower = np.maximum(np.concatenate([form.lb, form.l, form.b]), -1e30)
            sense = np.zeros(upper.size, dtype=np.intc)
            sense[form.nx + form.C.shape[0]:] = 5  # the task equality rows
            out.append((form.H.copy(), form.g.copy(), np.vstack([form.C, form.A]), upper, lower, sense))
        return solve(form, allowance)

    backend._solve_qp = record
    ctrl = Controller(robot, scenario.stack(robot), backend)
    ctrl.reset(scenario.q0)
    for k in range(len(t)):
        ctrl.step(q[k], dq[k], float(t[k]))
    return out


def native_daqp(qps: list[tuple]) -> None:
    """daqp on the recorded QPs: cold, warm started (dual_start), persistent Model; solve time,
    iterations and the whole Python call [µs], and the largest torque difference to cold [N m]."""
    cold = None
    for mode in ("cold", "dual_start", "model"):
        wall, solve, iterations, xs, lam, model = [], [], [], [], None, None
        for H, f, A, upper, lower, sense in qps:
            start = time.perf_counter()
            if mode == "model":
                if model is None:
                    model = daqp.Model()
                    model.setup(H, f, A, upper, lower, sense)
                    model.settings = {"zero_tol": 1e-13}
                else:
                    model.update(H=H, f=f, A=A, bupper=upper, blower=lower)
                x, _, _, info = model.solve()
            else:
                warm = {"dual_start": lam} if mode == "dual_start" and lam is not None else {}
                x, _, _, info = daqp.solve(H, f, A, upper, lower, sense, zero_tol=1e-13, **warm)
            wall.append(time.perf_counter() - start)
            solve.append(info["solve_time"])
            iterations.append(info["iterations"])
            lam = np.array(info["lam"])
            xs.append(np.array(x))
        xs = np.array(xs)
        cold = xs if cold is None else cold
        print(f"daqp {mode:10s}: solve median {1e6 * np.median(solve):.1f} µs, iterations median "
              f"{np.median(iterations):.0f} max {max(iterations)}, Python call median {1e6 * np.median(wall):.1f} µs "
              f"p99 {1e6 * np.percentile(wall, 99):.1f} µs; "
              f"max |τ − cold τ| {np.abs(xs[:, :7] - cold[:, :7]).max():.1e} N m")


def casadi_daqp(qps: list[tuple]) -> None:
    """casadi's daqp conic (through its buffer, as the compiled QP calls it) on the recorded QPs, cold
    and with the previous multipliers as lam_x0 / lam_a0: whether casadi passes a warm start on."""
    nx, nc = qps[0][0].shape[0], qps[0][2].shape[0]
    conic = ca.conic("daqp_bench", "daqp", {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(nc, nx)},
                     {"error_on_fail": False, "daqp": {"iter_limit": 200, "zero_tol": 1e-13}})
    h, g, a, lba, uba, lbx, ubx, x0, lam_x0, lam_a0 = (np.zeros(shape) for shape in (
        (nx, nx), nx, (nx, nc), nc, nc, nx, nx, nx, nx, nc))
    x, cost, lam_a, lam_x = np.zeros(nx), np.zeros(1), np.zeros(nc), np.zeros(nx)
    buffer, call = conic.buffer()
    for i, arr in enumerate((h, g, a, lba, uba, lbx, ubx, x0, lam_x0, lam_a0)):
        buffer.set_arg(i, memoryview(arr))
    for i, arr in enumerate((x, cost, lam_a, lam_x)):
        buffer.set_res(i, memoryview(arr))
    cold = None
    for warm in (False, True):
        lam_x0[:], lam_a0[:] = 0.0, 0.0
        times, xs = [], []
        for H, f, A, upper, lower, _ in qps:
            h[:], g[:], a[:] = H.T, f, A.T  # column-major
            lba[:], uba[:], lbx[:], ubx[:] = lower[nx:], upper[nx:], lower[:nx], upper[:nx]
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
            xs.append(x.copy())
            if warm:
                lam_x0[:], lam_a0[:] = lam_x, lam_a
        xs = np.array(xs)
        cold = xs if cold is None else cold
        print(f"casadi daqp {'lam0 warm' if warm else 'cold':9s}: call median {1e6 * np.median(times):.1f} µs, "
              f"p99 {1e6 * np.percentile(times, 99):.1f} µs; "
              f"max |τ − cold τ| {np.abs(xs[:, :7] - cold[:, :7]).max():.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--scales", default="1,0.28,0.18")
    args = parser.parse_args()
    states = tightened_states(args.steps)
    for scale in (float(s) for s in args.scales.split(",")):
        r = replay(*states, scale)
        print(f"box x{r['scale']:.2f}: median {r['median_over_T0']:.1f}·T0, p99 {r['p99_over_T0']:.1f}·T0 "
              f"(T0 {r['T0_us']:.2f} µs); no solve {r['no_solve_share']:.0%}, two solves {r['two_solve_share']:.0%}; "
              f"1 solve {r['one_solve_median_over_T0']}, 2 solves {r['two_solve_median_over_T0']} (·T0 medians); "
              f"conic {r['conic_per_solve_us']:.1f} µs, check {r['check_per_solve_us']:.1f} µs per solve")
        print("   parts (median ·T0):", {k: round(v, 2) for k, v in r["parts_median_over_T0"].items()})
        print("   status:", r["status"])
    qps = weighted_qps(*states, 0.18)
    native_daqp(qps)
    casadi_daqp(qps)


if __name__ == "__main__":
    main()
