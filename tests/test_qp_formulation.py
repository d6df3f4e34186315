"""The QP formulation: joint-limit acceleration bounds and the torque box are never empty."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rcmqp.limits.joint_limits import FR3_LIMITS
from rcmqp.solvers.qp.formulation import joint_acceleration_bounds

DT = 1e-3


@settings(max_examples=200, deadline=None)
@given(
    u=hnp.arrays(float, 7, elements=st.floats(-0.2, 1.2)),
    v=hnp.arrays(float, 7, elements=st.floats(-6.0, 6.0)),
    brake=st.floats(0.5, 50.0),
)
def test_joint_bounds_nonempty_and_contain_stop(u, v, brake):
    """For any state, even outside the limits, lo ≤ hi and the stop-now acceleration −q̇/dt is
    inside [lo, hi] (to rounding: 1e-9 relative)."""
    lim = FR3_LIMITS
    q = lim.q_min + u * (lim.q_max - lim.q_min)
    lo, hi = joint_acceleration_bounds(q, v, lim, DT, np.full(7, brake))
    tol = 1e-9 * (1 + np.abs(v) / DT)
    assert np.all(lo <= hi + tol)
    stop = -v / DT
    assert np.all(lo <= stop + tol) and np.all(stop <= hi + tol)


@settings(max_examples=40, deadline=None)
@given(u=hnp.arrays(float, 7, elements=st.floats(0.0, 1.0)), brake=st.floats(0.5, 50.0))
def test_joint_bounds_keep_a_viable_joint_inside(u, brake):
    """Starting at rest inside the limits, always taking the most aggressive admissible
    acceleration towards the upper limit never crosses it (500 steps)."""
    lim = FR3_LIMITS
    q = lim.q_min + u * (lim.q_max - lim.q_min)
    dq = np.zeros(7)
    for _ in range(500):
        _, hi = joint_acceleration_bounds(q, dq, lim, DT, np.full(7, brake))
        dq = dq + hi * DT
        q = q + dq * DT
        assert np.all(q <= lim.q_max + 1e-12)
        assert np.all(np.abs(dq) <= lim.dq_max + 1e-9)
