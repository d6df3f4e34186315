"""Gain files, the depth gain schedule (interpolation, measured depth, smooth switching) and the
damping ratios of the scenario."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rcmqp.app.experiments import Realism, base_scenario, case_scenario
from rcmqp.app.gains import (
    DEFAULT_SMOOTHING,
    GAIN_RESOLUTION,
    DepthScheduledGains,
    GainSchedule,
    GainSet,
    lever_ratio,
    load_gains,
    load_schedule,
    save_gains,
    save_schedule,
)
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.experiments import _observer_gain
from rcmqp.cli.main import build_parser, main
from rcmqp.cli.options import scenario_from
from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.sim.sensing import SensedRobot
from rcmqp.solvers.closed_form import ClosedForm

SMOOTHING = DEFAULT_SMOOTHING
LOW = GainSet(800.0, 0.8, 500.0, 1.2, 2.0, 0.9, 40.0)
HIGH = GainSet(3200.0, 1.4, 2000.0, 0.6, 8.0, 1.5, 90.0)


def test_default_scenario_gains_are_the_critically_damped_defaults_bit_for_bit(robot):
    stack = SpiralScenario().stack(robot)
    for name, kp in (("rcm", 1500.0), ("tip", 1000.0)):
        task = stack.task(name)
        assert np.array_equal(task.kp, np.full(task.size, kp))
        assert np.array_equal(task.kd, 2.0 * np.sqrt(np.full(task.size, kp)))
    scenario = SpiralScenario(zeta_rcm=0.5, zeta_tip=2.0, kp_null=4.0, zeta_null=1.5)
    stack = scenario.build()[0].stack
    np.testing.assert_allclose(stack.task("rcm").kd, 0.5 * 2.0 * np.sqrt(1500.0), rtol=1e-15)
    np.testing.assert_allclose(stack.task("tip").kd, 2.0 * 2.0 * np.sqrt(1000.0), rtol=1e-15)
    np.testing.assert_allclose(stack.task("nullspace").kd, 1.5 * 2.0 * 2.0, rtol=1e-15)


def test_gain_file_round_trip_and_errors(tmp_path):
    path = save_gains(tmp_path / "g.json", LOW, tuning={"trial": 3})
    assert load_gains(path) == LOW
    assert json.loads(path.read_text())["tuning"] == {"trial": 3}
    no_observer = replace(LOW, observer_gain=None)
    assert load_gains(save_gains(tmp_path / "n.json", no_observer)) == no_observer
    data = json.loads(path.read_text())
    for gains, message in (({**data["gains"], "kp_rcm": -1.0}, "kp_rcm"), ({**data["gains"], "kp_foo": 1.0}, "kp_foo"),
                           ({**data["gains"], "zeta_tip": float("nan")}, "zeta_tip")):
        (tmp_path / "bad.json").write_text(json.dumps({**data, "gains": gains}))
        with pytest.raises(InvalidInputError, match=message):
            load_gains(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(InvalidInputError, match="rcmqp-gains"):
        load_gains(tmp_path / "other.json")
    with pytest.raises(InvalidInputError, match="no such gain file"):
        load_gains(tmp_path / "missing.json")


def test_schedule_file_round_trip_and_errors(tmp_path):
    schedule = GainSchedule((0.25, 0.75), (LOW, HIGH), "lever_ratio", 60.0)
    loaded = load_schedule(save_schedule(tmp_path / "s.json", schedule))
    assert loaded.alphas == schedule.alphas and loaded.gains == schedule.gains
    assert (loaded.variable, loaded.observer_gain) == ("lever_ratio", 60.0)
    data = json.loads((tmp_path / "s.json").read_text())
    data["points"] = data["points"][::-1]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        load_schedule(tmp_path / "bad.json")
    with pytest.raises(InvalidInputError, match="variable"):
        GainSchedule((0.5,), (LOW,), "depth")
    with pytest.raises(InvalidInputError, match="one gain set per"):
        GainSchedule((0.25, 0.5), (LOW,))
    for point, value, match in ((0, "abc", r"points\[0\]\.alpha must be a number"), (1, None, r"points\[1\]\.alpha"),
                                ("observer_gain", "abc", "observer_gain must be positive")):
        wrong = json.loads((tmp_path / "s.json").read_text())
        if point == "observer_gain":
            wrong["observer_gain"] = value
        else:
            wrong["points"][point]["alpha"] = value
        (tmp_path / "wrong.json").write_text(json.dumps(wrong))
        with pytest.raises(InvalidInputError, match=match):
            load_schedule(tmp_path / "wrong.json")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe")
    with pytest.raises(InvalidInputError, match="not a readable gain file"):
        load_schedule(tmp_path / "binary.json")


def _close(a: GainSet, b: GainSet) -> bool:
    """Equal up to the rounding of exp(log(kp)), observer gain aside."""
    return all(getattr(a, k) == pytest.approx(getattr(b, k), rel=1e-14) for k in GainSet().scenario_fields())


def test_schedule_interpolates_kp_geometrically_and_zeta_linearly():
    schedule = GainSchedule((0.25, 0.75), (LOW, HIGH))
    assert _close(schedule.at(0.25), LOW)
    mid = schedule.at(0.5)
    assert mid.kp_rcm == pytest.approx(np.sqrt(800.0 * 3200.0), rel=1e-12)
    assert mid.kp_tip == pytest.approx(1000.0, rel=1e-12)
    assert mid.zeta_rcm == pytest.approx(1.1, rel=1e-12)
    assert mid.zeta_null == pytest.approx(1.2, rel=1e-12)
    # held outside the knots
    assert schedule.at(0.1) == schedule.at(0.25)
    assert _close(schedule.at(0.9), HIGH)
    # in the lever-arm ratio: the midpoint is where (1 − α)/α is halfway between the knots' ratios
    lever = GainSchedule((0.25, 0.75), (LOW, HIGH), "lever_ratio")
    r = 0.5 * (lever_ratio(0.25) + lever_ratio(0.75))
    at = lever.at(1.0 / (1.0 + r))
    assert at.kp_rcm == pytest.approx(mid.kp_rcm, rel=1e-12)
    assert at.zeta_tip == pytest.approx(mid.zeta_tip, rel=1e-12)
    # α = 0.5 (ratio 1) is 3/4 of the way from ratio 3 (α = 0.25) to 1/3 (α = 0.75)
    assert lever.at(0.5).kp_rcm == pytest.approx(800.0**0.25 * 3200.0**0.75, rel=1e-12)


@given(st.floats(0.25, 0.75), st.floats(0.25, 0.75))
def test_schedule_is_continuous_and_monotone_between_knots(a, b):
    schedule = GainSchedule((0.25, 0.5, 0.75), (LOW, GainSet(1500.0, 1.0, 1000.0, 1.0, 4.0, 1.2), HIGH))
    lo, hi = sorted((a, b))
    assert schedule.at(lo).kp_rcm <= schedule.at(hi).kp_rcm * (1 + 1e-12)
    assert abs(np.log(schedule.at(a).kp_tip / schedule.at(b).kp_tip)) <= np.log(1000 / 500) / 0.25 * abs(a - b) + 1e-12


def _scheduled_run(case: str, schedule: GainSchedule, duration: float, realism: Realism, switch_to=None,
                   switch_at: float = 0.3, smoothing: float | None = None):
    """Run ``case`` with ``schedule``; optionally replace the schedule at ``switch_at`` [s] (a depth
    step across a knot). The safety layer has no rate limit, so the log holds the raw commands."""
    s = replace(case_scenario(case, base_scenario(duration, turns=4 * duration / 30)), realism=realism.joints,
                gain_schedule=schedule)
    model = s.robot().with_scaled_masses(realism.link_mass_scale, realism.tool_mass_scale)
    controller, simulation = s.build(None, model)
    backend = controller.backend
    if smoothing is not None:
        backend.smoothing = smoothing
    io = SimulatedRobot(simulation)
    if realism.sensing.active:
        io = SensedRobot(io, realism.sensing)
    alphas = []
    step = backend.step

    def recording_step(terms, stack, q, dq, t):
        if switch_to is not None and abs(t - switch_at) < 1e-9:
            backend.schedule = switch_to
        tau = step(terms, stack, q, dq, t)
        alphas.append(backend.alpha)
        return tau

    backend.step = recording_step
    log = RunLog()
    run_loop(controller, io, s.steps, log, False, SafetyLayer(FR3_LIMITS.tau_max, np.full(7, 1e9), ramp_time=0))
    return log.arrays(), np.array(alphas), controller, s


def test_measured_depth_follows_the_moving_trocar_and_sets_the_gains():
    schedule = GainSchedule((0.2, 0.3), (LOW, HIGH))
    arrays, alphas, controller, scenario = _scheduled_run("d", schedule, 0.6, Realism.ideal(), smoothing=0.0)
    length = scenario.robot().tool.length
    # independent of the backend's along-shaft projection: the trocar–tip distance (trocar on the shaft)
    depth = np.linalg.norm(arrays["p_tip"] - arrays["trocar"], axis=1) / length
    assert np.abs(arrays["rcm_residual"]).max() < 1e-4
    np.testing.assert_allclose(alphas, depth, atol=1e-6)
    assert alphas[0] == pytest.approx(0.25, abs=1e-9)
    assert np.ptp(alphas) > 0.04  # the trocar moved the depth
    at = schedule.at(alphas[-1])  # unfiltered: the gains of the last step's depth, to the gain resolution
    rcm, tip, null = (controller.stack.task(n) for n in ("rcm", "tip", "nullspace"))
    tol = GAIN_RESOLUTION * 1.01  # in log kp and in ζ; kd = 2 ζ √kp then within ~(1/ζ + 1/2) tol, ζ ≥ 0.6 here
    np.testing.assert_allclose(np.log(rcm.kp), np.log(at.kp_rcm), rtol=0, atol=tol)
    np.testing.assert_allclose(rcm.kd, 2 * at.zeta_rcm * np.sqrt(at.kp_rcm), rtol=3 * tol)
    np.testing.assert_allclose(tip.kd, 2 * at.zeta_tip * np.sqrt(at.kp_tip), rtol=3 * tol)
    np.testing.assert_allclose(np.log(null.kp), np.log(at.kp_null), rtol=0, atol=tol)
    # filtered (0.05 s): lags a first-order filter's worth behind the changing target
    _, alphas, controller, _ = _scheduled_run("d", schedule, 0.6, Realism.ideal())
    target = np.array([schedule.vector(a)[0] for a in alphas])
    slope = np.abs(np.diff(target)).max() / 1e-3
    lag = abs(np.log(controller.stack.task("rcm").kp[0]) - target[-1])
    assert 0.0 < lag <= 0.05 * slope


def test_a_gain_switch_adds_a_small_fraction_of_the_torque_rate_limit():
    """A depth step that triples every gain at once: the command differs from the run without the
    step by at most 10 % of the FR3’s 1000 N m/s rate limit per step (measured ~3 %; unsmoothed ~43 %). Realism
    on (friction, mass error, velocity filter, delay, actuator rate limit) except the encoder noise,
    whose chatter would otherwise differ between the two gain levels for reasons other than the step."""
    realism = replace(Realism(), sensing=replace(Realism().sensing, noise_std=0.0))
    start = GainSchedule((0.5,), (GainSet(),))
    tripled = GainSchedule((0.5,), (GainSet(4500.0, 1.0, 3000.0, 1.0, 15.0, 1.0),))
    with_step, *_ = _scheduled_run("b", start, 0.4, realism, switch_to=tripled, smoothing=SMOOTHING)
    without, *_ = _scheduled_run("b", start, 0.4, realism, smoothing=SMOOTHING)
    jump = np.abs(np.diff(with_step["tau"] - without["tau"], axis=0)).max(axis=1) / 1e-3  # [N m/s]
    assert np.all(jump[:299] == 0.0)
    assert 0.0 < jump.max() <= 0.1 * FR3_LIMITS.tau_rate_max.min()


def test_cli_gain_file_equals_the_same_gains_as_options(tmp_path):
    save_gains(tmp_path / "g.json", GainSet(2000.0, 1.0, 800.0, 1.0, 3.0, 1.0))
    args = ["run", "spiral", "--duration", "0.1", "--turns", "0.05", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "file"), "--gains", str(tmp_path / "g.json")]) == 0
    assert main([*args, "--out", str(tmp_path / "opt"), "--kp-rcm", "2000", "--kp-tip", "800", "--kp-null", "3"]) == 0
    file, opt = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("file", "opt"))
    assert file["tip_error_mean_abs_m"] == opt["tip_error_mean_abs_m"]
    assert file["rcm_residual_mean_abs_m"] == opt["rcm_residual_mean_abs_m"]
    default = tmp_path / "default"
    assert main([*args, "--out", str(default)]) == 0
    assert json.loads((default / "metrics.json").read_text())["tip_error_mean_abs_m"] != file["tip_error_mean_abs_m"]


def test_cli_run_and_table_take_a_gain_schedule(tmp_path, capsys):
    save_schedule(tmp_path / "s.json", GainSchedule((0.25, 0.75), (LOW, HIGH), observer_gain=50.0))
    out = tmp_path / "run"
    assert main(["run", "spiral", "--alpha", "0.5", "--duration", "0.1", "--turns", "0.05", "--no-progress",
                 "--out", str(out), "--gain-schedule", str(tmp_path / "s.json")]) == 0
    assert json.loads((out / "metrics.json").read_text())["controller"] == "closed-form+schedule"
    schedule = str(tmp_path / "s.json")
    args = build_parser().parse_args(["table", "--out", str(tmp_path / "t"), "--gain-schedule", schedule])
    assert scenario_from(args).gain_schedule.gains == (LOW, HIGH)
    assert _observer_gain(args) == 50.0
    assert main(["table", "--out", str(tmp_path / "x"), "--gains", str(tmp_path / "s.json")]) == 2
    assert "rcmqp-gains" in capsys.readouterr().err


def test_schedule_on_the_compiled_backend_matches_the_closed_form():
    """The compiled backend evaluates the whole step itself; the schedule drives it the same way."""
    from rcmqp.app.session import simulate
    from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

    schedule = GainSchedule((0.2, 0.3), (GainSet(800.0, 1.0, 500.0, 1.0, 2.0, 1.0), GainSet(1600.0, 1.0, 1000.0)))
    scenario = replace(case_scenario("d", base_scenario(0.3)), gain_schedule=schedule)
    closed, _ = simulate(scenario, None, False)
    compiled, metrics = simulate(scenario, CompiledClosedForm(jit=False), False)
    assert metrics["controller"] == "closed-form-compiled+schedule"
    assert DepthScheduledGains(CompiledClosedForm(jit=False), schedule).capabilities.compiled  # stays compiled
    assert not DepthScheduledGains(ClosedForm(), schedule).capabilities.compiled
    np.testing.assert_allclose(compiled["tau"], closed["tau"], rtol=0, atol=1e-7)
    unscheduled, _ = simulate(replace(scenario, gain_schedule=None), None, False)
    steps = len(unscheduled["tau"])  # the unscheduled gains let the fast spiral trip the RCM monitor
    assert np.abs(unscheduled["tau"] - closed["tau"][:steps]).max() > 1.0


def test_cli_refuses_a_gain_file_and_a_gain_schedule_together(tmp_path, capsys):
    save_gains(tmp_path / "g.json", GainSet())
    save_schedule(tmp_path / "s.json", GainSchedule((0.25, 0.75), (LOW, HIGH)))
    assert main(["run", "spiral", "--gains", str(tmp_path / "g.json"), "--gain-schedule", str(tmp_path / "s.json"),
                 "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "not allowed with argument --gains" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_metrics_record_the_gains_a_gain_file_gave(tmp_path):
    """metrics.json says which gains ran (a gain file may change after the run; config.toml holds only its path)."""
    tuned, schedule = GainSet(2000.0, 0.9, 800.0, 1.1, 3.0, 0.8), GainSchedule((0.25, 0.75), (LOW, HIGH))
    save_gains(tmp_path / "g.json", tuned)
    save_schedule(tmp_path / "s.json", schedule)
    args = ["run", "spiral", "--duration", "0.1", "--turns", "0.05", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "file"), "--gains", str(tmp_path / "g.json")]) == 0
    assert main([*args, "--out", str(tmp_path / "schedule"), "--gain-schedule", str(tmp_path / "s.json")]) == 0
    assert main([*args, "--out", str(tmp_path / "default")]) == 0
    file, scheduled, default = (json.loads((tmp_path / d / "metrics.json").read_text())["gains"]
                                for d in ("file", "schedule", "default"))
    assert file == tuned.scenario_fields() and default == GainSet().scenario_fields()
    assert scheduled.pop("schedule") == json.loads(json.dumps(asdict(schedule)))
    assert scheduled == schedule.at(0.5).scenario_fields()
    session = tmp_path / "session"  # a robot session too (it writes no config.toml)
    assert main(["robot", "--dry-run", "--no-pace", "--ramp-time", "0", *args[2:], "--gains", str(tmp_path / "g.json"),
                 "--out", str(session)]) in (0, 3)
    assert json.loads((session / "metrics.json").read_text())["gains"] == tuned.scenario_fields()
