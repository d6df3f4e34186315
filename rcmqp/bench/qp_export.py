"""The controller's QPs as a qpbenchmark test set: at chosen control steps the QP whose answer the controller
used, written as qpsolvers problems with the test-set module qpbenchmark loads."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import qpsolvers
from tqdm import tqdm

from rcmqp.app.platform import PlatformScenario, simulate_platform
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.bench import QP_FAMILIES
from rcmqp.bench.suite import TIGHT_SCALE, four_level_stack
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.qp import QP
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp.formulation import inequality_form
from rcmqp.solvers.registry import make_backend

MODULE = "rcmqp_qps"
"""The test-set module's name; qpbenchmark loads its class ``RcmqpQps``."""

TEST_SET = '''"""rcmqp's control-step QPs (written by `rcmqp qp-export`): `python rcmqp_qps.py run`, then
`python rcmqp_qps.py report --author NAME` (results in results/), or `qpbenchmark rcmqp_qps.py ...`."""

from pathlib import Path

from qpbenchmark.benchmark import main
from qpbenchmark.problem import Problem
from qpbenchmark.test_set import TestSet


class RcmqpQps(TestSet):
    """Weighted-stage QPs of rcmqp's torque controller, one .npz per control step in data/."""

    description = ("Small dense QPs of a torque controller holding a tool through a trocar: hard RCM rows, "
                   "slacked tip and posture levels, joint, torque and torque-rate bounds.")
    title = "rcmqp control-step QPs"
    sparse_only = False

    def __iter__(self):
        for path in sorted((Path(__file__).parent / "data").glob("*.npz")):
            yield Problem.load(str(path))


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    main(test_set_path=str(here / "rcmqp_qps.py"), results_path=str(here / "results" / "rcmqp_qps.csv"))
'''


def qp_problem(qp: QP) -> qpsolvers.Problem:
    """A stage's :class:`~rcmqp.formulation.qp.QP` as a qpsolvers problem: two-sided rows split into G x ≤ h
    (unbounded sides dropped), ±BIG bounds as ±inf (:func:`~rcmqp.solvers.qp.formulation.inequality_form`)."""
    A, b, G, h, lb, ub = inequality_form(qp, box_rows=False, fix=False)
    return qpsolvers.Problem(0.5 * (qp.H + qp.H.T), qp.g.copy(), G, h, A, b, lb, ub)


def known_solution(problem: qpsolvers.Problem, controller: Controller) -> np.ndarray | None:
    """x = [τ; 0; 0] of the closed form where it is the QP's minimizer (a stack of equality rows, and a
    high-accuracy daqp solve agreeing to 1e-8 relative), else None."""
    if controller.stack.has_bounds:
        return None
    tau = ClosedForm().solve(controller.problem)
    x = np.zeros(problem.P.shape[0])
    x[: tau.size] = tau
    solution = qpsolvers.solve_problem(problem, solver="daqp")
    if not solution.found or np.max(np.abs(solution.x - x)) > 1e-8 * (1.0 + np.max(np.abs(x))):
        return None
    return x


def _capture(controller: Controller, arrays: dict, count: int, name: str, out: Path, progress: bool = False) -> int:
    """Step the controller through the logged states of ``arrays`` (q, dq, t), writing at ``count`` steps spread
    over the last 90 % the QP of the stage whose answer the backend used (none where it fell back)."""
    steps, written = len(arrays["t"]), 0
    picks = set(np.linspace(steps // 10, steps - 1, min(count, steps)).astype(int).tolist())
    states = tqdm(zip(arrays["q"], arrays["dq"], arrays["t"], strict=True), desc=f"{name} QPs", total=steps,
                  disable=not progress, unit="step", mininterval=0.5)
    for k, (q, dq, t) in enumerate(states):
        controller.command(q, dq, t)
        accepted = [stage for stage, ok in controller.backend.stage_log if ok]
        if k not in picks or not accepted:
            continue
        problem = qp_problem(controller.backend.form.stage(accepted[-1]))
        known = known_solution(problem, controller)
        extra = {} if known is None else {"x_known": known}
        np.savez(out / f"{name}_{k:05d}_{accepted[-1]}.npz", P=problem.P, q=problem.q, G=problem.G, h=problem.h,
                 A=problem.A, b=problem.b, lb=problem.lb, ub=problem.ub, **extra)
        written += 1
    return written


def _spiral(out: Path, name: str, count: int, seed: int, progress: bool, scale: float | None = None,
            third: str | None = None) -> int:
    """QPs along the 4 s spiral (torque box times ``scale``; ``third``: the four-level stack's third level)."""
    scenario = SpiralScenario(duration=4.0)
    robot = scenario.robot()
    limits = None if scale is None else robot.limits.scaled_torque(scale)
    arrays, _ = simulate(scenario, make_backend("qp", "daqp", robot=robot, limits=limits), progress=progress)
    stack = scenario.stack(robot) if third is None else four_level_stack(robot, scenario, third)
    controller = Controller(robot, stack, make_backend("qp", "daqp", robot=robot, limits=limits))
    controller.reset(scenario.q0)
    return _capture(controller, arrays, count, name, out, progress)


def _random(out: Path, name: str, count: int, seed: int, progress: bool) -> int:
    """One QP at each of ``count`` random states within the joint ranges."""
    scenario = SpiralScenario(duration=4.0)
    robot = scenario.robot()
    rng = np.random.default_rng(seed)
    lim, written = robot.limits, 0
    for i in tqdm(range(count), desc=f"{name} QPs", disable=not progress, unit="QP"):
        q0 = lim.q_min + (lim.q_max - lim.q_min) * rng.uniform(0.1, 0.9, robot.n)
        dq = 0.3 * lim.dq_max * rng.uniform(-1.0, 1.0, robot.n)
        controller = Controller(robot, replace(scenario, q0=q0).stack(robot),
                                make_backend("qp", "daqp", robot=robot, rate_from_zero=False))
        controller.reset(q0)
        written += _capture(controller, {"q": [q0], "dq": [dq], "t": [0.5]}, 1, f"{name}{i:03d}", out)
    return written


def _platform(out: Path, name: str, count: int, seed: int, progress: bool) -> int:
    """QPs along the three-arm platform's run with the clearance bound."""
    scenario = PlatformScenario(clearance=True, duration=2.0)
    arrays, _, _ = simulate_platform(scenario, make_backend("qp", "daqp", robot=scenario.platform()), progress)
    controller, _ = scenario.build(make_backend("qp", "daqp", robot=scenario.platform()))
    return _capture(controller, arrays, count, name, out, progress)


FAMILIES: dict[str, Callable[[Path, str, int, int, bool], int]] = dict(zip(QP_FAMILIES, (
    partial(_spiral, scale=TIGHT_SCALE), _random, partial(_spiral, third="elbow"), _platform), strict=True))
"""Each family's writer: (folder, file prefix, QPs, seed, progress bars) -> QPs written."""


def export(out: str | Path, count: int = 25, seed: int = 0, only: tuple[str, ...] = (),
           progress: bool = True) -> dict[str, int]:
    """Write the test set into ``out`` (``rcmqp_qps.py`` and ``data/*.npz``, replacing a family's earlier QPs), with
    ``progress`` bars; the number of QPs per family."""
    unknown = set(only) - set(FAMILIES)
    if unknown:
        raise InvalidInputError(f"qp-export: unknown famil(ies) {sorted(unknown)}; known: {', '.join(FAMILIES)}")
    out = Path(out)
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(exist_ok=True)
    (out / f"{MODULE}.py").write_text(TEST_SET)
    written = {}
    for name, run in FAMILIES.items():
        if not only or name in only:
            for old in data.glob(f"{name}*.npz"):  # an earlier export's: the set holds this one's only
                old.unlink()
            written[name] = run(data, name, count, seed, progress)
    return written
