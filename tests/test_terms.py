"""The shared per-step evaluation equals pinocchio's individual algorithms."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.exceptions import FrameNotFoundError
from rcmqp.model.terms import ModelTerms
from tests.conftest import random_state

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_terms_match_individual_algorithms(robot, seed):
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    terms = ModelTerms(robot)
    tip = terms.require(robot.tip_frame)
    terms.update(q, dq, 0.5)
    model, data = robot.model, robot.model.createData()
    M = pin.crba(model, data, q)
    np.testing.assert_allclose(terms.M, M, atol=1e-12)
    np.testing.assert_allclose(terms.Minv @ M, np.eye(7), atol=1e-9)
    np.testing.assert_allclose(terms.h, pin.rnea(model, data, q, dq, np.zeros(7)), atol=1e-10)
    np.testing.assert_allclose(terms.g, pin.computeGeneralizedGravity(model, data, q), atol=1e-10)
    pin.forwardKinematics(model, data, q, dq, np.zeros(7))
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    frame = terms.frame(tip)
    np.testing.assert_allclose(frame.position, data.oMf[tip].translation, atol=1e-12)
    np.testing.assert_allclose(frame.jacobian, pin.getFrameJacobian(model, data, tip, LWA), atol=1e-12)
    np.testing.assert_allclose(frame.velocity, pin.getFrameVelocity(model, data, tip, LWA).vector, atol=1e-12)
    drift = pin.getFrameClassicalAcceleration(model, data, tip, LWA).vector
    np.testing.assert_allclose(frame.drift, drift, atol=1e-10)


def test_require_unknown_frame(robot):
    with pytest.raises(FrameNotFoundError, match="tool_tip"):
        ModelTerms(robot).require("no_frame")
