"""The safety layer on its own: ramp-in, torque bounds (with gravity), torque-rate limit, finite
guard, the stop sequence and the watchdog."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS
from rcmqp.runtime.safety import DEFAULT_RAMP_TIME, SafetyLayer, SafetyStop

DT = 1e-3
STEP = 1000.0 * DT  # FR3 rate limit per step [N m]


def test_defaults_are_the_fr3_limits():
    layer = SafetyLayer()
    np.testing.assert_array_equal(layer.tau_max, FR3_LIMITS.tau_max)
    np.testing.assert_array_equal(layer.tau_rate_max, FR3_LIMITS.tau_rate_max)
    assert layer.ramp_time == DEFAULT_RAMP_TIME
    assert layer.step_budget == 1e-3


def test_ramp_is_smooth_from_zero_to_one():
    layer = SafetyLayer(ramp_time=0.5)
    scale = np.array([layer.ramp(k, DT) for k in range(700)])
    assert scale[0] == 0.0
    assert np.all(np.diff(scale) >= 0)
    assert np.all(scale[500:] == 1.0)
    assert scale[250] == pytest.approx(0.5)
    assert np.max(np.abs(np.diff(scale, 2))) < 1e-4  # no kink
    assert SafetyLayer(ramp_time=0.0).ramp(0, DT) == 1.0


def test_first_command_is_zero_with_ramp_and_at_most_one_step_without():
    command = np.full(7, 50.0)
    assert np.all(SafetyLayer(ramp_time=0.5).filter(command, 0, DT) == 0.0)
    np.testing.assert_allclose(SafetyLayer(ramp_time=0.0).filter(command, 0, DT), STEP)


def test_rate_and_bounds_hold_for_wild_commands():
    rng = np.random.default_rng(0)
    layer = SafetyLayer(ramp_time=0.0)
    gravity = np.array([0.0, -30.0, 0.0, 20.0, 0.0, 1.0, 0.0])
    previous = np.zeros(7)
    for k in range(3000):
        wild = rng.normal(0, 300, 7) if k % 7 else np.full(7, 1e4 * (-1) ** k)
        out = layer.filter(wild, k, DT, gravity)
        assert np.all(np.abs(out - previous) <= STEP + 1e-12)
        assert np.all(np.abs(out + gravity) <= FR3_LIMITS.tau_max + 1e-12)
        previous = out
    assert layer.rate_limited_steps > 0 and layer.clipped_steps > 0


def test_commands_inside_the_limits_pass_unchanged():
    layer = SafetyLayer(ramp_time=0.0)
    commands = 0.3 * np.sin(np.linspace(0, 3, 500))[:, None] * np.ones(7)
    for k, c in enumerate(commands):
        np.testing.assert_array_equal(layer.filter(c, k, DT), c)
    assert layer.rate_limited_steps == 0 and layer.clipped_steps == 0


def _clipped_reference(layer: SafetyLayer, command, g, previous, dt: float):
    """The filter's law written as the two clips on arrays: (result, bounds bound, rate bound)."""
    bounded = np.minimum(np.maximum(command, -layer.tau_max - g), layer.tau_max - g)
    step = layer.tau_rate_max * dt
    limited = np.minimum(np.maximum(bounded, previous - step), previous + step)
    return limited, bool(np.any(bounded != command)), bool(np.any(limited != bounded))


def test_filter_equals_the_two_clips_bit_for_bit():
    """Commands inside, on and beyond the torque bounds and the rate step (the layer tests the usual,
    unbound step on floats and clips the others): the same bits and the same counters as the clips."""
    rng = np.random.default_rng(3)
    layer = SafetyLayer(ramp_time=0.0)
    tau_max, step = layer.tau_max, layer.tau_rate_max * DT
    clipped = limited = changed = 0
    for i in range(2500):
        g = rng.normal(0.0, 5.0, 7)
        previous = layer.previous.copy()
        kind = i % 5
        if kind == 0:  # inside everything
            command = previous + rng.uniform(-0.9, 0.9, 7) * step
        elif kind == 1:  # exactly on a rate or torque bound on some joints
            command = previous + rng.uniform(-0.5, 0.5, 7) * step
            joints = rng.random(7) < 0.3
            command[joints] = np.where(rng.random(7) < 0.5, previous + step, previous - step)[joints]
            command[0] = tau_max[0] - g[0] if i % 8 == 1 else command[0]
        elif kind == 2:  # just beyond the rate step on one joint
            command = previous.copy()
            command[i % 7] += np.nextafter(step[i % 7], np.inf) * (1 if i % 3 else -1)
        elif kind == 3:  # within the rate step, on or beyond the torque bound on one joint (through g)
            command = previous + rng.uniform(-0.5, 0.5, 7) * step
            g[i % 7] = tau_max[i % 7] - command[i % 7] + 1e-9 * (i % 2)
        else:  # wild
            command = rng.normal(0.0, 200.0, 7)
        expected, clips, rates = _clipped_reference(layer, command, g, previous, DT)
        out = layer.filter(command, i, DT, g)
        assert out.tobytes() == expected.tobytes() and layer.previous.tobytes() == expected.tobytes(), i
        clipped += clips
        limited += rates
        changed += clips or rates
        assert (layer.clipped_steps, layer.rate_limited_steps, layer.changed_steps) == (clipped, limited, changed), i
        assert out is not command and out is not layer.previous and layer.previous is not command
    assert 0 < clipped < 2500 and 0 < limited < 2500 and max(clipped, limited) < changed < clipped + limited
    note = layer.changes(keeps_limits=False)
    assert f"changed the command on {changed} of 2500 steps ({clipped} clipped, {limited} rate-limited)" in note
    assert "--backend qp" in note and "--backend qp" not in layer.changes(keeps_limits=True)
    layer.reset()
    assert layer.changes(keeps_limits=False) == ""


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_command_raises_with_a_reason(bad):
    layer = SafetyLayer(ramp_time=0.0)
    command = np.zeros(7)
    command[3] = bad
    with pytest.raises(SafetyStop, match="non-finite command") as err:
        layer.filter(command, 12, DT)
    assert err.value.step == 12
    assert layer.check_state(np.full(7, np.nan), np.zeros(7), 0.0) is not None
    assert layer.check_state(np.zeros(7), np.zeros(7), 0.0) is None


def test_wrong_shape_is_a_stop():
    with pytest.raises(SafetyStop, match="shape"):
        SafetyLayer().filter(np.zeros(6), 0, DT)


def test_stop_sequence_reaches_zero_at_the_rate_limit():
    layer = SafetyLayer(ramp_time=0.0)
    command = np.zeros(7)
    for k in range(40):
        command = layer.filter(np.array([30.0, -30.0, 5, 0, 2, -2, 0.5]), k, DT)
    sequence = layer.stop_sequence(DT)
    assert np.all(sequence[-1] == 0.0)
    diffs = np.abs(np.diff(np.vstack([command, *sequence]), axis=0))
    assert np.all(diffs <= STEP + 1e-12)
    assert len(sequence) == 30
    assert [np.all(c == 0) for c in layer.stop_sequence(DT)] == [True]


def test_watchdog_counts_overruns_and_reports_timing():
    layer = SafetyLayer(step_budget=1e-3)
    for busy in (2e-4, 3e-4, 1.5e-3, 2e-4, 4e-3):
        layer.watch(busy / 2, busy, 1e-3)
    report = layer.report()
    assert report["watchdog_overruns"] == 2
    assert report["busy"]["max_us"] == pytest.approx(4000.0)
    assert report["period"]["median_us"] == pytest.approx(1000.0)
    layer.reset()
    assert layer.report()["watchdog_overruns"] == 0 and layer.report()["period"]["median_us"] is None


@pytest.mark.parametrize("kwargs", [{"ramp_time": -1.0}, {"step_budget": 0.0}, {"tau_max": -np.ones(7)},
                                    {"tau_max": np.ones(6)}])
def test_invalid_settings_are_rejected(kwargs):
    with pytest.raises(InvalidInputError):
        SafetyLayer(**kwargs)


def test_the_limits_are_the_layer_s_own_and_fixed():
    """The filter keeps the limits as floats: a caller's array changed in place, or limits assigned and reset,
    left its lower torque bound at the old value (−50 N m passed a 5 N m limit)."""
    given = np.full(7, 87.0)
    layer = SafetyLayer(tau_max=given, ramp_time=0.0)
    given[:] = 5.0
    np.testing.assert_array_equal(layer.tau_max, np.full(7, 87.0))
    with pytest.raises(AttributeError):
        layer.tau_max = np.full(7, 5.0)
    with pytest.raises(ValueError, match="read-only"):
        layer.tau_rate_max[0] = 1e6
    np.testing.assert_array_equal(layer.filter(np.full(7, -200.0), 0, 1.0), np.full(7, -87.0))


def test_an_assigned_previous_command_is_the_rate_limit_s_start():
    layer = SafetyLayer(ramp_time=0.0)
    layer.previous = np.full(7, 10.0)
    np.testing.assert_array_equal(layer.filter(np.full(7, 10.5), 0, DT), np.full(7, 10.5))  # within a step
    np.testing.assert_array_equal(layer.filter(np.zeros(7), 1, DT), np.full(7, 10.5 - STEP))
    previous = layer.previous
    previous[:] = 0.0  # a copy: the layer keeps its own
    np.testing.assert_array_equal(layer.previous, np.full(7, 10.5 - STEP))
    for bad in (np.full(7, np.nan), np.zeros(6)):  # a NaN start made the filter's output NaN
        with pytest.raises(InvalidInputError, match=r"SafetyLayer\.previous must be a finite command of shape"):
            layer.previous = bad


def test_timing_report_matches_numpy_percentiles_to_the_bin_width():
    rng = np.random.default_rng(3)
    period = 1e-3 + rng.normal(0.0, 2e-5, 50_000)
    layer = SafetyLayer()
    for p in period:
        layer.watch(p / 3, p / 2, p)
    report = layer.report()
    jitter = np.abs(period - np.median(period))
    for key, x in (("period", period), ("period_jitter", jitter)):
        x = np.sort(x)
        for q, name in ((50, "median_us"), (99, "p99_us")):
            rank = int(q / 100 * (len(x) - 1))  # a nearest rank is within a sample of numpy's, each to the bin width
            assert abs(report[key][name] - 1e6 * np.percentile(x, q)) <= 0.3 + 1e6 * (x[rank + 2] - x[rank - 1])
    assert report["period"]["max_us"] == pytest.approx(1e6 * period.max(), rel=1e-12)
    assert report["period_jitter"]["max_us"] == pytest.approx(1e6 * jitter.max(), rel=1e-9, abs=0.2)


@pytest.mark.parametrize("dt", [-1e-3, 0.0, float("nan"), float("inf")])
def test_a_period_that_is_not_positive_and_finite_is_refused(dt):
    """With dt < 0 the rate clip moved a zero command by tau_rate_max·|dt| each step (−5 N m after 5 steps); with NaN
    the layer returned NaN."""
    layer = SafetyLayer(ramp_time=0.0)
    with pytest.raises(InvalidInputError, match="SafetyLayer: dt must be a positive, finite period"):
        layer.filter(np.zeros(7), 0, dt)
