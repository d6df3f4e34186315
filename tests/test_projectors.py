"""The projector identities of the projected law on many random states, with the stack's own J_c and M."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.trajectory import FixedPoint
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import random_state, tool_points

# M has entries of order 1e-3..1; its condition number on the Panda stays below ~1e4, so
# products of a few such matrices carry round-off ~1e-12; 1e-10 leaves margin, and any wrong
# sign or term would show up at order 1.
TOL = 1e-10


def _problem(robot, seed):
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    p_r, p_t, _ = tool_points(robot, q)
    alpha = rng.uniform(0.2, 0.8)
    stack = TaskStack([
        RCM(FixedPoint(p_t + alpha * (p_r - p_t) + 0.002 * rng.standard_normal(3))),
        TipTracking(FixedPoint(p_t + 0.01 * rng.standard_normal(3))),
        NullSpaceImpedance(),
    ])
    terms = ModelTerms(robot)
    stack.bind(terms)
    stack.reset(q)
    terms.update(q, dq, 0.0)
    return stack.evaluate(terms)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_projector_identities(robot, seed):
    problem = _problem(robot, seed)
    n = robot.n
    I = np.eye(n)
    Jc, M, Minv = problem.levels[0].jacobian, problem.M, problem.Minv
    P = I - np.linalg.pinv(Jc) @ Jc
    lam_c = np.linalg.inv(Jc @ Minv @ Jc.T)
    Nc = I - Minv @ Jc.T @ lam_c @ Jc
    Mf = P @ M + (I - P)
    np.testing.assert_allclose(P @ P, P, atol=TOL)
    np.testing.assert_allclose(P, P.T, atol=TOL)
    np.testing.assert_allclose(Jc @ P, 0, atol=TOL)
    np.testing.assert_allclose(np.linalg.solve(Mf, P), Nc @ Minv, atol=TOL)
    np.testing.assert_allclose(P @ Nc.T @ P, P, atol=TOL)
    np.testing.assert_allclose(Jc @ Minv @ Nc.T, 0, atol=TOL)
    # the stack's own decomposition is the same one
    np.testing.assert_allclose(problem.levels[0].inertia, lam_c, rtol=1e-9)
    J = problem.levels[1].jacobian
    np.testing.assert_allclose(problem.levels[1].projected, Nc @ Minv @ J.T, atol=TOL)
