"""Trajectories: profile boundary values, and derivatives against finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rcmqp.app.trajectory import FixedPoint, SinusoidalPoint, SmoothProfile, Spiral, TrapezoidalProfile
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI


def test_trapezoid_boundaries_and_continuity():
    profile = TrapezoidalProfile(20.0, 0.2)
    assert profile(0.0) == (0.0, 0.0, 0.0)
    assert profile(20.0)[0] == pytest.approx(1.0)
    assert profile(25.0) == (1.0, 0.0, 0.0)
    ts = np.linspace(0, 20, 20001)
    s = np.array([profile(t)[0] for t in ts])
    assert np.all(np.diff(s) >= 0)
    assert np.max(np.abs(np.diff(s))) < 1e-4  # continuous position


@pytest.mark.parametrize("traj", [
    Spiral(np.array([0.3, 0.0, 0.2]), turns=4.0),
    Spiral(np.array([0.3, 0.0, 0.2]), turns=4.0, profile=SmoothProfile(20.0)),
    SinusoidalPoint(np.array([0.3, 0.0, 0.2]), 0.04, 0.2),
])
@pytest.mark.parametrize("t", [1.3, 7.7, 12.1, 18.9])
def test_derivatives_match_finite_differences(traj, t):
    h = 1e-5
    _, v, a = traj(t)
    np.testing.assert_allclose(v, (traj(t + h)[0] - traj(t - h)[0]) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(a, (traj(t + h)[1] - traj(t - h)[1]) / (2 * h), atol=1e-7)


def test_smooth_profile_keeps_the_trapezoids_path_and_has_a_continuous_acceleration():
    """Same s at the phase ends and the same cruise as the trapezoid; ṡ and s̈ are the derivatives of
    s (central differences inside each phase); s̈ is continuous with jerk at most π A / t_a, where the
    trapezoid's s̈ steps by its whole acceleration at each corner."""
    smooth, trapezoid = SmoothProfile(20.0, 0.2), TrapezoidalProfile(20.0, 0.2)
    for t in (0.0, 4.0, 10.0, 16.0, 20.0, 25.0):
        assert smooth(t)[0] == pytest.approx(trapezoid(t)[0], abs=1e-15), t
    assert smooth(10.0)[1] == trapezoid(10.0)[1]
    h = 1e-5
    for t in np.linspace(0.05, 19.95, 200):
        if min(abs(t - c) for c in (4.0, 16.0)) < 2 * h:
            continue
        _, ds, dds = smooth(t)
        assert ds == pytest.approx((smooth(t + h)[0] - smooth(t - h)[0]) / (2 * h), abs=1e-9)
        assert dds == pytest.approx((smooth(t + h)[1] - smooth(t - h)[1]) / (2 * h), abs=1e-8)
    ts = np.linspace(-0.5, 20.5, 210001)
    acc = np.array([smooth(t)[2] for t in ts])
    peak = 2.0 / (16.0 * 4.0)  # A = 2 v / t_a, v = 1 / (T − t_a)
    assert acc.max() == pytest.approx(peak, rel=1e-6)
    step = ts[1] - ts[0]
    assert np.abs(np.diff(acc)).max() <= np.pi * peak / 4.0 * step * (1 + 1e-6)
    trapezoid_acc = np.array([trapezoid(t)[2] for t in ts])
    assert np.abs(np.diff(trapezoid_acc)).max() == pytest.approx(1.0 / (16.0 * 4.0))


def test_spiral_geometry():
    start = np.array([0.3, 0.0, 0.2])
    spiral = Spiral(start, radius=0.02, pitch=0.015, turns=4.0, direction=-1.0)
    np.testing.assert_allclose(spiral(0.0)[0], start, atol=1e-15)
    end = spiral(20.0)[0]
    np.testing.assert_allclose(end, start + [0.0, 0.0, -0.06], atol=1e-12)
    centre = start - [0.02, 0.0, 0.0]
    for t in (3.0, 9.0, 15.0):
        lateral = spiral(t)[0][:2] - centre[:2]
        assert np.linalg.norm(lateral) == pytest.approx(0.02, abs=1e-12)


def test_bad_profile():
    with pytest.raises(InvalidInputError, match="duration"):
        TrapezoidalProfile(0.0)
    with pytest.raises(InvalidInputError, match="accel_fraction"):
        TrapezoidalProfile(1.0, 0.7)


@pytest.mark.parametrize("traj", [
    Spiral(np.array([0.3, 0.0, 0.2]), turns=4.0),
    Spiral(np.array([0.3, 0.0, 0.2]), turns=4.0, profile=SmoothProfile(20.0)),
    SinusoidalPoint(np.array([0.3, 0.0, 0.2]), 0.04, 0.2, axis=(1.0, 2.0, -1.0)),
    FixedPoint(np.array([0.3, -0.1, 0.2])),
])
def test_traced_formula_equals_the_numerical_one(traj):
    """The formula the compiled step traces gives what traj(t) gives, also on the profile's phase
    boundaries (0, 4, 16, 20 s) and outside [0, T]."""
    t = ca.SX.sym("t")
    traced = ca.Function("traj", [t], [ca.vertcat(*traj.expression(CASADI, t))])
    for time in (-1.0, 0.0, 1e-9, 2.5, 4.0, 4.0 + 1e-12, 9.3, 16.0, 19.9, 20.0, 23.0):
        expected = np.concatenate(traj(time))
        np.testing.assert_allclose(np.array(traced(time)).ravel(), expected, rtol=1e-15, atol=1e-15)


def test_trajectories_own_their_points():
    """A point given to a trajectory is copied: changing (or freeing, for a view of pinocchio's
    Data) the caller's array later does not move the trajectory."""
    start = np.array([0.3, 0.0, 0.4])
    trajectories = (FixedPoint(start), SinusoidalPoint(start, 0.01, 0.5), Spiral(start, 0.01, 0.0, 1.0))
    before = [traj(0.7)[0].copy() for traj in trajectories]
    start[:] = 9.0
    for traj, p in zip(trajectories, before, strict=True):
        np.testing.assert_array_equal(traj(0.7)[0], p)


def test_scenario_points_outlive_their_model_terms():
    """The scenario's initial tool points are own arrays, not views of a model's Data that is
    gone once the call returns."""
    from rcmqp.app.scenarios import SpiralScenario

    scenario = SpiralScenario()
    for p in scenario.initial_points(scenario.robot()):
        assert p.flags.owndata


def test_a_fixed_point_cannot_be_moved_in_place():
    """Its signal is read once and the simulation places it once: an in-place edit would be
    ignored silently, so the position is read only."""
    point = FixedPoint(np.array([0.3, -0.1, 0.2]))
    with pytest.raises(ValueError, match="read-only"):
        point.position[0] = 0.4


def test_smooth_timing_removes_the_torque_rate_spikes_of_the_trapezoid():
    """The spiral (10 s, perfect model, no tissue) with each timing: the trapezoid's acceleration steps at
    its corners give torque-rate peaks far above the smooth timing's, with the same path."""
    from dataclasses import replace

    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.app.session import simulate

    peaks, ends = {}, {}
    for timing in ("trapezoid", "smooth"):
        scenario = SpiralScenario(duration=10.0, timing=timing)
        arrays, metrics = simulate(replace(scenario), progress=False)
        peaks[timing], ends[timing] = metrics["torque_rate_max_abs_nm_s"], arrays["p_tip"][-1]
    assert peaks["smooth"] < 0.1 * peaks["trapezoid"], peaks
    np.testing.assert_allclose(ends["smooth"], ends["trapezoid"], atol=1e-4)
    with pytest.raises(InvalidInputError, match="timing"):
        SpiralScenario(timing="cubic")
