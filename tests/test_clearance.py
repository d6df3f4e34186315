"""Instrument clearance: the shaft-to-shaft distance, its Jacobian and bias against finite
differences and an independent distance; the casadi trace; the bound held by a QP backend."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.platform import LEFT, RIGHT, PlatformScenario, _segment_distance_sampled, simulate_platform
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI, NUMPY
from rcmqp.model.platform import ArmSpec, Platform, placement
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.tasks.clearance import InstrumentClearance, closest_parameters, segment_distance_rows

FACING = placement((0.6, 0.1, 0.0), (0.0, 0.0, np.pi))
PLATFORM = Platform.build([ArmSpec("a", "panda"), ArmSpec("b", "panda", base=FACING)])
TASK = InstrumentClearance(("a/tool_ref", "a/tool_tip"), ("b/tool_ref", "b/tool_tip"))
TERMS = ModelTerms(PLATFORM)
TASK.bind(TERMS)


def rows_at(q, dq):
    TERMS.update(q, dq, 0.0)
    return segment_distance_rows(NUMPY, *(TERMS.frame(i) for i in TASK.frame_ids), dq)


def state(seed: int):
    rng = np.random.default_rng(seed)
    return (PLATFORM.q0 + 0.4 * rng.standard_normal(PLATFORM.n), rng.standard_normal(PLATFORM.n),
            rng.standard_normal(PLATFORM.n))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_distance_rate_jacobian_and_bias_match_finite_differences(seed):
    """ḋ = J q̇ against a central difference of d along q̇; d̈ = J q̈ + b against a central difference
    of ḋ along q(t) = q + q̇ t + ½ q̈ t² (the closest points move, clamp or not)."""
    q, dq, qdd = state(seed)
    _, rate, jac, bias = rows_at(q, dq)
    h = 1e-6
    fd_rate = (rows_at(q + h * dq, dq)[0] - rows_at(q - h * dq, dq)[0]) / (2 * h)
    assert abs(jac @ dq - rate) < 1e-12
    assert abs(fd_rate - rate) < 1e-7 * (1 + abs(rate))

    def central(h):
        ahead = rows_at(q + h * dq + 0.5 * h * h * qdd, dq + h * qdd)[1]
        behind = rows_at(q - h * dq + 0.5 * h * h * qdd, dq - h * qdd)[1]
        return (ahead - behind) / (2 * h)

    # Richardson: the central difference's h² error cancelled; with the shafts millimetres apart at ~1 m/s it alone
    # was 1.4e-3 off at h = 1e-5 (converging as h²: 1.4e-1 at 1e-4, 1.4e-5 at 1e-6; seed 1084)
    fd_acc = (4 * central(0.5e-5) - central(1e-5)) / 3
    assert abs(fd_acc - (jac @ qdd + bias)) < 1e-5 * (1 + abs(fd_acc))


def test_both_closest_point_cases_are_sampled():
    """The random states above reach interior and clamped closest points (both code paths)."""
    kinds = set()
    for seed in range(200):
        q, dq, _ = state(seed)
        TERMS.update(q, dq, 0.0)
        f = [TERMS.frame(i) for i in TASK.frame_ids]
        s, u = closest_parameters(NUMPY, f[0].position, f[1].position - f[0].position, f[2].position,
                                  f[3].position - f[2].position)
        kinds.add((bool(0 < s < 1), bool(0 < u < 1)))
    assert len(kinds) >= 3


def test_distance_equals_an_independent_computation():
    """Closed form vs dense sampling of one shaft with point-to-segment distances to the other."""
    for seed in range(50):
        q, dq, _ = state(seed)
        dist = rows_at(q, dq)[0]
        f = [TERMS.frame(i).position for i in TASK.frame_ids]
        sampled = _segment_distance_sampled(f[0], f[1], f[2], f[3], samples=4001)
        assert dist <= sampled + 1e-12
        assert sampled - dist < 0.59 / 4000


def test_casadi_trace_equals_numpy():
    q, dq, _ = state(7)
    TERMS.update(q, dq, 0.0)
    frames = [TERMS.frame(i) for i in TASK.frame_ids]
    n = PLATFORM.n
    syms = [FrameState(ca.SX.sym(f"R{k}", 3, 3), ca.SX.sym(f"p{k}", 3), ca.SX.sym(f"J{k}", 6, n),
                       ca.SX.sym(f"v{k}", 6), ca.SX.sym(f"a{k}", 6)) for k in range(4)]
    dq_sym, par = ca.SX.sym("dq", n), ca.SX.sym("par", 3)
    traced = TASK.bounds(CASADI, syms, ca.SX.sym("q", n), dq_sym, ca.SX(0, 1), par, 1e-3)
    inputs = [x for f in syms for x in (f.rotation, f.position, f.jacobian, f.velocity, f.drift)] + [dq_sym, par]
    fn = ca.Function("clearance", inputs, list(traced))
    values = [x for f in frames for x in (f.rotation, f.position, f.jacobian, f.velocity, f.drift)]
    out = fn(*values, dq, TASK.parameters())
    expected = TASK.bounds(NUMPY, frames, q, dq, None, TASK.parameters(), 1e-3)
    for got, want in zip(out, expected, strict=True):
        np.testing.assert_allclose(np.array(got).reshape(np.shape(want)), want, rtol=1e-12, atol=1e-12)


def test_closed_form_refuses_the_clearance_bound():
    scenario = PlatformScenario(clearance=True)
    platform = scenario.platform()
    with pytest.raises(InvalidInputError, match="clearance"):
        Controller(platform, scenario.stack(platform), ClosedForm())


def _qp_with_bounds():
    from rcmqp.solvers.registry import make_backend

    backend = make_backend("qp", solver="proxsuite")
    if not backend.capabilities.inequality_rows:
        pytest.skip("no QP backend enforces inequality rows yet (Capabilities.inequality_rows is False)")
    return backend


def test_qp_holds_the_clearance_and_the_rcms():
    """With the bound the simulated shafts stay ≥ d_min − 0.5 mm apart (MuJoCo geometry, sampled
    distance; measured: d_min to 1e-11 m) while every RCM holds (measured ≤ 0.6 µm); without it the
    same references bring them within 1 mm."""
    scenario = PlatformScenario(clearance=True, duration=4.0)
    steps = 1200  # the instruments' references meet at t = 1 s
    _, held, _ = simulate_platform(scenario, _qp_with_bounds(), progress=False, steps=steps)
    assert held["shaft_distance_min_m"] > scenario.d_min - 5e-4
    for arm in ("endoscope", LEFT, RIGHT):
        assert held[f"{arm}/sim_trocar_to_shaft_max_m"] < 5e-6
    _, free, _ = simulate_platform(PlatformScenario(clearance=False, duration=4.0), ClosedForm(), progress=False,
                                   steps=steps)
    assert free["shaft_distance_min_m"] < 1e-3
