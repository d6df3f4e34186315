"""Per-step time of the compiled QP backend (target: a QP with torque and joint limits
≤ 7·T0), next to the closed forms and the uncompiled casadi daqp backend, in one run.

Method: that of ``rcmqp bench`` (rcmqp/bench.py), restricted to these rows: the 20 s spiral is
simulated once with the closed form, ``--steps`` consecutive states from t = 2 s are replayed
through each controller; T0 is the median ``pin.computeAllTerms`` timed right before each step of
the same replay (own Data), so each row's ×T0 is to its own interleaved T0. Limits variants as in
bench.py: off, inactive (FR3), active (torque box 0.8·max|τ_cf|/τ_max), infeasible (box ×0.1 of
that and ``hard_first=True``: every step first meets an infeasible all-hard QP, skipped after it
failed by the sticky stage choice), and two more, see :data:`VARIANTS`. (The "fallback" rows'
accuracy column compares with the closed form on the unmodified states: ignore it.)
"Infeasible step max" is the longest step on which some QP stage failed.

Usage: ``python benchmarks/compiled_qp.py [--steps 4000] [--out benchmarks/results]`` writes
OUT/compiled_qp.json and OUT/compiled_qp.md. Not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import numpy as np

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate, write_json
from rcmqp.bench.suite import (
    States,
    limit_options,
    machine_info,
    qp_backends,
    summary,
    time_compute_all_terms,
    time_steps,
)
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

ROWS = ("compiled-qp-daqp", "compiled-qp-qpoases", "casadi-daqp")
VARIANTS = ("off", "inactive", "active", "infeasible", "infeasible, not sticky", "fallback")
"""bench.py's variants, plus "infeasible, not sticky" (the all-hard QP tried, and failing, on every
step: the cost of detecting infeasibility each step) and "fallback" (the spiral states with joint 1
moved to 1 mm below its upper limit at +2.5 rad/s: the weighted QP itself is infeasible on every
step, so every step ends with the clipped closed form after a failed solve)."""


def _options(variant: str, limits, active_scale: float) -> dict:
    if variant == "infeasible, not sticky":
        return limit_options("infeasible", limits, active_scale) | {"sticky": False}
    if variant == "fallback":
        return limit_options("inactive", limits, active_scale)
    return limit_options(variant, limits, active_scale)


def _fallback_states(states: States, limits) -> States:
    """``states`` with joint 1 at 1 mm below its upper limit moving towards it at 2.5 rad/s."""
    q, dq = states.q.copy(), states.dq.copy()
    q[:, 0] = limits.q_max[0] - 1e-3
    dq[:, 0] = 2.5
    return States(q, dq, states.t)


def run(steps: int, rows: tuple[str, ...] = ROWS) -> dict:
    """Time the closed forms and ``rows`` on ``steps`` replayed spiral states; the result dict."""
    started = time.perf_counter()
    result: dict = {"machine": machine_info()}
    scenario = SpiralScenario(duration=20.0)
    arrays, _ = simulate(scenario, ClosedForm(), progress=False)
    sl = slice(2000, 2000 + steps)
    states = States(arrays["q"][sl], arrays["dq"][sl], arrays["t"][sl])
    robot = scenario.robot()
    gc.collect()
    result["T0_standalone_us"] = float(np.median(time_compute_all_terms(robot.model, states)))

    def controller(backend) -> Controller:
        ctrl = Controller(robot, scenario.stack(robot), backend)
        ctrl.reset(scenario.q0)
        return ctrl

    backends: dict[str, dict] = {}
    cf = time_steps(controller(ClosedForm()), states, progress=False)
    reference = cf.tau
    backends["closed-form"] = summary(cf, None) | {"max_rel_diff_vs_closed_form": 0.0}
    result["T0_us"] = backends["closed-form"]["T0_us"]
    backends["closed-form-compiled"] = summary(time_steps(controller(CompiledClosedForm()), states,
                                                          progress=False), reference)
    ratio = np.abs(reference).max(axis=0) / robot.limits.tau_max
    active_scale = 0.8 * float(ratio.max())
    result["active_torque_limit_scale"] = active_scale
    factories = qp_backends()
    for name in rows:
        if name not in factories:
            backends[name] = {"error": "not installed"}
            continue
        for variant in VARIANTS:
            if variant == "fallback" and not name.startswith("compiled"):
                continue
            backend = factories[name](**_options(variant, robot.limits, active_scale))
            replay = _fallback_states(states, robot.limits) if variant == "fallback" else states
            times = time_steps(controller(backend), replay, progress=False, budget_s=20.0)
            backends[f"{name} [limits {variant}]"] = summary(times, reference)
    result["backends"] = backends
    result["wall_time_s"] = time.perf_counter() - started
    return result


def markdown(result: dict) -> str:
    """A table of the rows: median, p99, max, ×T0 (interleaved), accuracy, statuses."""
    lines = [f"T0 = {result['T0_us']:.2f} µs interleaved (closed-form replay), {result['T0_standalone_us']:.2f} µs "
             f"alone; load average at start {result['machine']['load_average_at_start']}.", "",
             "| backend [limits] | median [µs] | p99 [µs] | max [µs] | T0 [µs] | ×T0 | p99/median "
             "| max rel. diff vs closed form | infeasible step max [µs] | statuses |",
             "|" + "---|" * 10]
    for name, e in result["backends"].items():
        if "error" in e:
            lines.append(f"| {name} | {e['error']} |" + " |" * 8)
            continue
        diff = e["max_rel_diff_vs_closed_form"]
        inf = e["infeasible_step_max_us"]
        lines.append(f"| {name} | {e['step_median_us']:.1f} | {e['step_p99_us']:.1f} | {e['step_max_us']:.0f} | "
                     f"{e['T0_us']:.2f} | {e['step_over_T0']:.2f} | {e['p99_over_median']:.2f} | "
                     f"{'–' if diff is None else f'{diff:.1e}'} | {'–' if inf is None else f'{inf:.0f}'} | "
                     f"{e['status_counts']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    result = run(args.steps)
    out = Path(args.out)
    write_json(out / "compiled_qp.json", result)
    (out / "compiled_qp.md").write_text(markdown(result))
    print(markdown(result))
    print(f"wrote {out / 'compiled_qp.json'} in {result['wall_time_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
