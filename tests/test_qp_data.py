"""The QP data of :mod:`rcmqp.limits.step`: joint-limit bounds from the viability rule, the torque
box, and joint rows that are compatible with the box by construction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rcmqp.formulation.ops import CASADI, NUMPY
from rcmqp.limits import FR3_LIMITS, LimitState
from rcmqp.limits import step as limits_step
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.robot import RobotModel

DT = 1e-3


@settings(max_examples=200, deadline=None)
@given(
    u=hnp.arrays(float, 7, elements=st.floats(-0.2, 1.2)),
    v=hnp.arrays(float, 7, elements=st.floats(-6.0, 6.0)),
    brake=st.floats(0.5, 50.0),
    jerk=st.one_of(st.none(), st.floats(10.0, 5000.0)),
)
def test_viable_bounds_never_empty(u, v, brake, jerk):
    """For any state, even outside the limits, lo ≤ hi; without a jerk the stop-now acceleration
    −q̇/dt lies inside (to rounding: 1e-9 relative)."""
    lim = FR3_LIMITS
    q = lim.q_min + u * (lim.q_max - lim.q_min)
    lo, hi = viable_acceleration_bounds(NUMPY, q, v, lim.q_min, lim.q_max, lim.dq_max, np.full(7, brake), DT,
                                        None if jerk is None else np.full(7, jerk))
    tol = 1e-9 * (1 + np.abs(v) / DT)
    assert np.all(lo <= hi + tol)
    if jerk is None:
        stop = -v / DT
        assert np.all(lo <= stop + tol) and np.all(stop <= hi + tol)


@settings(max_examples=40, deadline=None)
@given(u=hnp.arrays(float, 7, elements=st.floats(0.0, 1.0)), brake=st.floats(0.5, 50.0),
       push=st.sampled_from([1.0, -1.0]))
def test_bounds_keep_a_braking_joint_inside(u, brake, push):
    """An actuator that can decelerate at a_b, always driven as hard as the bounds allow towards a
    limit, never crosses the position or the velocity limit (1500 steps, from rest)."""
    lim = FR3_LIMITS
    q = lim.q_min + u * (lim.q_max - lim.q_min)
    dq = np.zeros(7)
    a_b = np.full(7, brake)
    for _ in range(1500):
        lo, hi = viable_acceleration_bounds(NUMPY, q, dq, lim.q_min, lim.q_max, lim.dq_max, a_b, DT)
        acc = np.maximum(hi, -a_b) if push > 0 else np.minimum(lo, a_b)
        dq = dq + acc * DT
        q = q + dq * DT
        assert np.all(q <= lim.q_max + 1e-12) and np.all(q >= lim.q_min - 1e-12)
        assert np.all(np.abs(dq) <= lim.dq_max + 1e-9)


@settings(max_examples=40, deadline=None)
@given(brake=st.floats(0.5, 50.0), jerk=st.floats(20.0, 5000.0), push=st.sampled_from([1.0, -1.0]))
def test_speed_approach_respects_the_jerk(brake, jerk, push):
    """An actuator that changes its acceleration by at most j·dt per step, driven as hard as the
    bounds allow, reaches the speed limit without passing it by more than one step of jerk (j dt²):
    the jerk term ends the acceleration in time (far from any position limit, 1500 steps)."""
    lim = FR3_LIMITS
    far = np.full(7, 1e6)
    q, dq, acc = np.zeros(7), np.zeros(7), np.zeros(7)
    a_b, j = np.full(7, brake), np.full(7, jerk)
    for _ in range(1500):
        lo, hi = viable_acceleration_bounds(NUMPY, q, dq, -far, far, lim.dq_max, a_b, DT, j)
        acc = np.clip(hi if push > 0 else lo, acc - j * DT, acc + j * DT)
        dq = dq + acc * DT
        q = q + dq * DT
        assert np.all(np.abs(dq) <= lim.dq_max + j * DT**2)


def test_same_data_from_numpy_and_casadi():
    """Joint bounds, torque box, the step's limit data and the fallback torque traced with CASADI
    equal the numpy ones (one formula, two namespaces), also through :class:`CompiledStepLimits`."""
    import casadi as ca

    rng = np.random.default_rng(0)
    robot = RobotModel.panda()
    limits = FR3_LIMITS.scaled_torque(0.3)
    syms = [ca.SX.sym(k, 7) for k in ("q", "dq", "h", "g", "c")]
    m_sym = ca.SX.sym("M", 7, 7)
    minv_sym = ca.SX.sym("Minv", 7, 7)

    def evaluate(ops, q, dq, M, Minv, h, g, c):
        state = LimitState(q, dq, M, Minv, h, g, c, 1.0, DT)
        acc, jerk = limits_step.braking(ops, limits, state, 0.5, 5.0, 0.5)
        lo, hi = limits_step.joint_acceleration_bounds(ops, limits, state, acc, jerk)
        t_lo, t_hi = limits_step.torque_box(ops, limits, state)
        qdd_b = limits_step.braking_torque(ops, state, lo, hi, t_lo, t_hi)[1]
        w_lo, w_hi = limits_step.compatible_acceleration_bounds(ops, lo, hi, qdd_b)
        step = limits_step.step_limits(ops, limits, state, 0.5, 5.0, 0.5)
        return [lo, hi, t_lo, t_hi, w_lo, w_hi, *step, limits_step.fallback_torque(ops, state, 20.0 * h, step)]

    fn = ca.Function("limits", [syms[0], syms[1], m_sym, minv_sym, *syms[2:]],
                     evaluate(CASADI, syms[0], syms[1], m_sym, minv_sym, *syms[2:]))
    step_fn = limits_step.CompiledStepLimits(limits, 7)
    for _ in range(20):
        q = rng.uniform(FR3_LIMITS.q_min, FR3_LIMITS.q_max)
        dq = rng.normal(0, 2.0, 7)
        M = robot.mass_matrix(q) if hasattr(robot, "mass_matrix") else _mass(robot, q)
        Minv = np.linalg.inv(M)
        h, g, c = rng.normal(0, 10, 7), rng.normal(0, 10, 7), rng.normal(0, 5, 7)
        want = evaluate(NUMPY, q, dq, M, Minv, h, g, c)
        got = fn(q, dq, M, Minv, h, g, c)
        for w, x in zip(want, got, strict=True):
            np.testing.assert_allclose(np.asarray(x).ravel(), w, rtol=1e-12, atol=1e-9)
        compiled = step_fn.evaluate(LimitState(q, dq, M, Minv, h, g, c, 1.0, DT), 0.5, 5.0, 0.5)
        for w, x in zip(want[6:12], compiled, strict=True):
            np.testing.assert_allclose(x, w, rtol=1e-12, atol=1e-9)


def _mass(robot, q):
    import pinocchio as pin

    return pin.crba(robot.model, robot.model.createData(), q)


@pytest.mark.parametrize("scale", [0.05, 0.3])
def test_compatible_joint_rows_meet_the_torque_box(scale):
    """At fast states near the limits under a small torque box, the braking torque lies in the box
    and its acceleration in the widened joint bounds (so a stage with slacked task rows is feasible),
    and where nothing needs widening the bounds are unchanged. The fallback torque keeps both for
    any torque, and is the torque itself where that keeps them (the midpoint of τ_b and a kept torque)."""
    rng = np.random.default_rng(1)
    robot = RobotModel.panda()
    limits = FR3_LIMITS.scaled_torque(scale)
    widened = 0
    for _ in range(200):
        q = rng.uniform(FR3_LIMITS.q_min, FR3_LIMITS.q_max)
        dq = rng.uniform(-1.5, 1.5, 7) * FR3_LIMITS.dq_max
        M = _mass(robot, q)
        Minv = np.linalg.inv(M)
        h = rng.normal(0, 5, 7)
        state = LimitState(q, dq, M, Minv, h, h, rng.normal(0, 3, 7), 1.0, DT)
        lo, hi = limits_step.joint_acceleration_bounds(NUMPY, limits, state,
                                                *limits_step.braking(NUMPY, limits, state, 0.5, 5.0, 0.5))
        t_lo, t_hi = limits_step.torque_box(NUMPY, limits, state)
        assert np.all(t_lo <= t_hi) and np.all(np.abs(t_lo) <= FR3_LIMITS.tau_max * scale + 1e-12)
        tau_b, qdd_b = limits_step.braking_torque(NUMPY, state, lo, hi, t_lo, t_hi)
        w_lo, w_hi = limits_step.compatible_acceleration_bounds(NUMPY, lo, hi, qdd_b)
        assert np.all(tau_b >= t_lo) and np.all(tau_b <= t_hi)
        assert np.all(w_lo <= qdd_b) and np.all(qdd_b <= w_hi)
        assert np.all(w_lo <= lo) and np.all(w_hi >= hi)
        # the fallback keeps the rows and the box for any torque, and leaves a torque that keeps them as it is
        step = limits_step.step_limits(NUMPY, limits, state, 0.5, 5.0, 0.5)
        far = limits_step.fallback_torque(NUMPY, state, h + M @ rng.normal(0, 200, 7), step)
        for tau in (h + M @ rng.normal(0, 200, 7), 0.5 * (far + step.tau_brake)):  # the 2nd keeps them (convex)
            kept = limits_step.fallback_torque(NUMPY, state, tau, step)
            qdd = Minv @ (kept - h)
            room = 1e-9 * (1 + np.abs(qdd))
            assert np.all(kept >= t_lo - 1e-12) and np.all(kept <= t_hi + 1e-12)
            assert np.all(qdd >= step.acc_lo - room) and np.all(qdd <= step.acc_hi + room)
        np.testing.assert_allclose(kept, tau, rtol=1e-9, atol=1e-9)
        inside = np.all(qdd_b >= lo - 1e-9) and np.all(qdd_b <= hi + 1e-9)
        if inside:
            np.testing.assert_allclose(w_lo, lo, atol=1e-9)
            np.testing.assert_allclose(w_hi, hi, atol=1e-9)
        widened += not inside
    assert widened > 0  # the small box really conflicts with the joint rows somewhere
