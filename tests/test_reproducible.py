"""The same simulated QP run gives bit-identical logs whatever the machine's load (the default budget
is a work cap): the tightened spiral (T = 2 s, torques x0.28, limits bind), run quiet and with a
CPU-burning process on every core."""

from __future__ import annotations

import multiprocessing
import os
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from rcmqp.app.experiments.base import BackendChoice
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate

SOLVERS = ("daqp", "proxsuite", "osqp", "clarabel", "compiled:daqp")
SCALE = 0.28
WALL_CLOCK = ("compute_time",)
"""Log arrays that measure the machine, not the run."""


def _burn() -> None:
    while True:
        pass


@contextmanager
def cpu_burners():
    """One busy process per core for the duration of the block (killed after)."""
    context = multiprocessing.get_context("fork")
    workers = [context.Process(target=_burn, daemon=True) for _ in range(os.cpu_count() or 1)]
    for worker in workers:
        worker.start()
    try:
        yield
    finally:
        for worker in workers:
            worker.kill()
            worker.join()


def _tightened_spiral(solver: str) -> dict:
    """`rcmqp run spiral --duration 2 --torque-limit-scale 0.28 --backend qp --solver S`: its log arrays."""
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    choice = BackendChoice("qp", solver, SCALE)
    backend, residual = choice.build(robot), choice.residual
    assert not backend.settings.budget.deadline
    arrays, _ = simulate(replace(scenario, residual=residual), backend, progress=False,
                         limits=robot.limits.scaled_torque(SCALE))
    return arrays


def test_qp_runs_are_bit_identical_under_load():
    quiet = {solver: _tightened_spiral(solver) for solver in SOLVERS}
    with cpu_burners():
        loaded = {solver: _tightened_spiral(solver) for solver in SOLVERS}
    for solver in SOLVERS:
        a, b = quiet[solver], loaded[solver]
        assert a.keys() == b.keys()
        assert any(str(s).startswith("relaxed") for s in a["status"])  # the limits bind
        for key in a.keys() - set(WALL_CLOCK):
            assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), (solver, key)
