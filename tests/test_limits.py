"""Joint limits: validation, the FR3 preset, torque scaling."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits


def test_fr3_preset_values():
    assert FR3_LIMITS.n == 7
    assert FR3_LIMITS.tau_max.tolist() == [87, 87, 87, 87, 12, 12, 12]
    assert FR3_LIMITS.q_max[3] == pytest.approx(-0.1518)
    assert np.all(FR3_LIMITS.tau_rate_max == 1000.0)


def test_scaled_torque_keeps_the_rest():
    half = FR3_LIMITS.scaled_torque(0.5)
    np.testing.assert_allclose(half.tau_max, FR3_LIMITS.tau_max / 2)
    np.testing.assert_array_equal(half.q_min, FR3_LIMITS.q_min)
    with pytest.raises(InvalidInputError, match="scale"):
        FR3_LIMITS.scaled_torque(0.0)


@pytest.mark.parametrize(
    ("change", "match"),
    [({"q_min": np.ones(2)}, "q_min must be below"), ({"dq_max": np.array([1.0, -1.0])}, "dq_max"),
     ({"tau_max": np.ones(3)}, r"tau_max must have shape \(2,\)")],
)
def test_invalid_limits(change, match):
    kwargs = {"q_min": -np.ones(2), "q_max": np.ones(2), "dq_max": np.ones(2), "tau_max": np.ones(2),
              "tau_rate_max": np.ones(2)} | change
    with pytest.raises(InvalidInputError, match=match):
        JointLimits(**kwargs)
