"""Tightened torque limits (FR3 x0.28) on a fast spiral (T = 2 s), MuJoCo closed loop: the QP keeps
the RCM residual clearly below what the closed form with clipped torques gives.

Measured (daqp, weighted mode, defaults): RCM residual max 0.0102 mm for the QP vs 0.0291 mm
clipped (2.9x), no torque-limit or torque-rate violation by the QP. Asserted: QP max below half
the clipped one, and the limits held.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from rcmqp.app.controllers import make_controller_backend
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate

SCALE = 0.28


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    limits = robot.limits.scaled_torque(SCALE)
    out = {}
    for backend in ("closed-form", "qp"):
        be, residual = make_controller_backend("P", backend, "daqp" if backend == "qp" else None, robot, SCALE)
        if backend == "qp":
            be.settings.time_budget = 0.0  # as the CLI, but no wall-time cut-off: a loaded machine must not change it
        _, metrics = simulate(replace(scenario, residual=residual), be, progress=False, limits=limits)
        out[backend] = metrics
    return out


def test_limits_bind_and_clipping_costs_rcm_accuracy(runs):
    assert runs["closed-form"]["status_counts"].get("clipped", 0) > 50  # the limits really bind
    assert runs["qp"]["qp_status_counts"].get("tip_relaxed", 0) > 0


def test_qp_rcm_residual_clearly_below_clipped_closed_form(runs):
    qp, cf = runs["qp"], runs["closed-form"]
    assert qp["rcm_residual_max_abs_m"] < 0.5 * cf["rcm_residual_max_abs_m"]
    assert max(qp["rcm_residual_mean_abs_m"]) < max(cf["rcm_residual_mean_abs_m"])


def test_qp_holds_torque_and_rate_limits(runs):
    qp = runs["qp"]
    assert qp["max_torque_limit_violation_nm"] <= 1e-9
    assert qp["max_torque_rate_violation_nm_s"] <= 1e-6
