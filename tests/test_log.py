"""The run log: recorded from memory snapshots of a compiled backend's problem it holds exactly
the numbers of the copy-each-quantity path (over chunk boundaries, and when a backend stops handing
out the same problem); the task-space monitor reads the last step's worst RCM residual in both."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.log import SNAPSHOT_CHUNK, RunLog, worst_residual
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.observer import ObservedBackend
from rcmqp.solvers.registry import make_backend

SCENARIO = SpiralScenario(duration=8.0, tissue_stiffness=300.0, tissue_damping=5.0)
STEPS = SNAPSHOT_CHUNK + 150  # one full chunk of snapshots and a part of the next


class SwitchingProblem(CompiledClosedForm):
    """The compiled closed form that, from step ``switch`` on, hands out a new problem object each
    step, with its own q (offset by 1 mrad, so a log that kept copying the first step's memory would
    hold other numbers): the log must fall back to copying each quantity."""

    def __init__(self, switch: int) -> None:
        super().__init__(jit=False)
        self.switch, self.steps = switch, 0

    def step(self, terms, stack, q, dq, t):
        tau = super().step(terms, stack, q, dq, t)
        self.steps += 1
        if self.steps > self.switch:
            self.problem = dataclasses.replace(self.problem, q=self.problem.q + 1e-3)
        return tau

    def command(self, terms, stack, q, dq, t):  # the loop's call, through this step
        return self.step(terms, stack, q, dq, t) - self.problem.g


def _run(backend, snapshot: bool, steps: int = STEPS) -> tuple[RunLog, dict]:
    controller, simulation = SCENARIO.build(backend)
    log = RunLog(steps, controller.robot.n, controller.problem_size_rcm(), snapshot=snapshot)
    monitored = []

    class Monitored(SimulatedRobot):  # what the loop's monitor saw after each step (record, then check)
        def read(self):
            if log.count:
                residual, tip = log.monitored()
                monitored.append(np.concatenate([residual, tip]))
            return super().read()

    run_loop(controller, Monitored(simulation), steps, log, progress=False)
    arrays = log.arrays()
    arrays["monitored"] = np.array(monitored)
    return log, arrays


@pytest.mark.parametrize(("name", "factory", "snapshots"), [
    ("numpy closed form", ClosedForm, False),
    ("compiled closed form", lambda: CompiledClosedForm(jit=False), True),
    ("compiled QP", lambda: make_backend("qp-compiled-daqp", robot=SCENARIO.robot()), True),
    ("observer, measured state", lambda: ObservedBackend(CompiledClosedForm(jit=False), estimate_state=False), True),
    ("observer, predicted state", lambda: ObservedBackend(CompiledClosedForm(jit=False), delay_steps=1), False),
    ("problem object changes", lambda: SwitchingProblem(switch=SNAPSHOT_CHUNK // 2), False),
])
def test_snapshot_log_holds_the_copied_numbers(name, factory, snapshots):
    """Bit for bit the same arrays (timing aside) as a log that copies each quantity each step,
    and the same monitored values."""
    log, fast = _run(factory(), snapshot=True)
    _, copied = _run(factory(), snapshot=False)
    assert (log._plan.snapshot is not None) == snapshots, name  # the path this case is about
    assert fast.keys() == copied.keys()
    for key in fast.keys() - {"compute_time"}:
        np.testing.assert_array_equal(fast[key], copied[key], err_msg=f"{name}: {key}")
    # seen after steps 0 … STEPS − 2: that step's RCM residual and tip position (one tool here)
    np.testing.assert_array_equal(fast["monitored"], np.hstack([fast["rcm_residual"][:-1], fast["p_tip"][:-1]]))
    assert np.all(np.isfinite(fast["error:tip"])) and np.all(np.isfinite(fast["constraint_acc_error"]))


def test_attributes_are_complete_after_the_loop():
    """run_loop flushes the snapshots: the attributes read after it (not only arrays()) hold every step."""
    controller, simulation = SCENARIO.build(CompiledClosedForm(jit=False))
    log = RunLog(300, controller.robot.n, controller.problem_size_rcm())
    run_loop(controller, SimulatedRobot(simulation), 300, log, progress=False)
    assert not np.any(np.isnan(log.rcm_residual)) and not np.any(log.p_tip == 0.0)
    np.testing.assert_array_equal(log.task_errors["tip"], log.arrays()["error:tip"])


def test_worst_residual_is_the_largest_norm():
    residuals = [np.array([1e-4, 0.0]), np.array([0.0, 8e-3]), np.array([-5e-3, 5e-3])]
    np.testing.assert_array_equal(worst_residual(residuals), [0.0, 8e-3])
    np.testing.assert_array_equal(worst_residual(residuals[:1]), residuals[0])
