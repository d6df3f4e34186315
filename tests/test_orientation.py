"""The axis-alignment task (tool roll): its rows against finite differences, the same rows traced in
casadi, its errors, and a 4-level stack with it met exactly at every level."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp import Controller, TaskStack
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI, NUMPY
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.tasks import RCM, AxisAlignment, NullSpaceImpedance, TipTracking
from tests.conftest import random_state, tool_points
from tests.test_rcm import check_along

# designed accelerations of O(1..100) through products with M⁻¹ (cond ≲ 1e4): round-off ~1e-11
TOL_ACC = 1e-8


def _frame(robot, q, dq=None, name="tool_ref"):
    terms = ModelTerms(robot)
    fid = terms.require(name)
    terms.update(q, np.zeros(robot.n) if dq is None else dq, 0.0)
    return terms, terms.frame(fid)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), axis=st.sampled_from("xyz"))
def test_alignment_rows_match_finite_differences(robot, seed, axis):
    rng = np.random.default_rng(seed)
    q0, dq0 = random_state(robot, rng)
    ddq = rng.standard_normal(robot.n)
    task = AxisAlignment(rng.standard_normal(3), axis=axis, target=0.3)
    rows = check_along(robot, task, q0, dq0, ddq, 0, "error", "error_rate")
    _, frame = _frame(robot, q0)
    assert rows.error[0] == pytest.approx(task.direction @ frame.rotation[:, "xyz".index(axis)] - 0.3, abs=1e-15)


def test_alignment_rows_trace_in_casadi_to_the_same_values(robot):
    rng = np.random.default_rng(4)
    q, dq = random_state(robot, rng)
    task = AxisAlignment([0.2, 1.0, -0.3], axis="x", target=0.1, kp=80.0)
    terms = ModelTerms(robot)
    task.bind(terms)
    terms.update(q, dq, 0.0)
    expected = task.evaluate(terms, NUMPY)[0]
    f = terms.frame(task.frame_ids[0])
    sym = [FrameState(*(ca.DM(x) for x in (f.rotation, f.position, f.jacobian, f.velocity, f.drift)))]
    traced = task.rows(CASADI, sym, ca.DM(q), ca.DM(dq), ca.DM(task.signal(0.0)), ca.DM(task.parameters()))
    for a, b in zip(traced, expected, strict=True):
        np.testing.assert_allclose(np.array(ca.evalf(a)).reshape(np.shape(b)), b, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("kwargs, match", [
    (dict(direction=[0.0, 0.0, 0.0]), "direction"),
    (dict(direction=[1.0, np.nan, 0.0]), "direction"),
    (dict(direction=[1.0, 0.0]), "direction"),
    (dict(axis="w"), "axis"),
    (dict(target=1.0), "target"),
    (dict(kp=-1.0), "kp"),
])
def test_alignment_checks_its_parameters_naming_the_task(kwargs, match):
    args = dict(direction=[0.0, 1.0, 0.0], name="roll") | kwargs
    with pytest.raises(InvalidInputError, match=f"roll: {match}"):
        AxisAlignment(**args)


def roll_stack(robot, q, rng) -> TaskStack:
    """RCM; tip; the tool's roll about its shaft (its x axis held ⟂ its y axis at q, plus a small
    offset); posture."""
    p_r, p_t, _ = tool_points(robot, q)
    _, frame = _frame(robot, q)
    roll = AxisAlignment(frame.rotation[:, 1].copy(), axis="x", target=0.02 * rng.standard_normal())
    return TaskStack([RCM(FixedPoint(p_t + 0.5 * (p_r - p_t) + 0.003 * rng.standard_normal(3))),
                      TipTracking(FixedPoint(p_t + 0.005 * rng.standard_normal(3))), roll, NullSpaceImpedance()])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_roll_below_rcm_and_tip_is_met_exactly_with_the_levels_above(robot, seed):
    """The roll is what RCM and tip leave free (joint 7 turns the tool about its shaft): its level
    is well conditioned wherever the tip's is, and all three levels get their designed accelerations
    (recomputed by pinocchio's ABA from the torque, not from the law's own rows)."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng, speed=0.3)
    ctrl = Controller(robot, roll_stack(robot, q, rng))
    ctrl.reset(q, check_trocar=False)
    tau = ctrl.step(q, dq, 0.0)
    assert np.all(np.isfinite(tau))
    ddq = pin.aba(robot.model, robot.model.createData(), q, dq, tau)
    levels = ctrl.problem.levels
    if not levels[1].ill_conditioned:  # next to an arm singularity the tip (and so the roll) is damped
        assert not levels[2].ill_conditioned
        for level in levels:
            np.testing.assert_allclose(level.jacobian @ ddq + level.bias, level.acc_des, atol=TOL_ACC)


def test_the_bench_roll_level_is_never_damped_along_the_spiral():
    """The 4-level stack of ``rcmqp bench`` with the tool roll: over the paper's spiral states no
    level is damped (the elbow-height variant is, on some: it is near-singular below RCM and tip)."""
    from dataclasses import replace

    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.app.session import simulate
    from rcmqp.bench.suite import four_level_stack

    scenario = SpiralScenario(duration=20.0)
    arrays, _ = simulate(replace(scenario, duration=4.0), None, False)
    robot = scenario.robot()
    damped = {}
    for third in ("roll", "elbow"):
        ctrl = Controller(robot, four_level_stack(robot, scenario, third))
        ctrl.reset(scenario.q0)
        damped[third] = 0
        for q, dq, t in zip(arrays["q"][::10], arrays["dq"][::10], arrays["t"][::10], strict=True):
            ctrl.step(q, dq, float(t))
            damped[third] += bool(ctrl.problem.ill_conditioned)
    assert damped["roll"] == 0 and damped["elbow"] > 0
