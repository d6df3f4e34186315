"""Each input guard: bad input gets an rcmqp error naming the parameter, before anything runs or
is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp import Controller, TaskStack
from rcmqp.app.experiments import check_holds_gravity
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import write_json
from rcmqp.app.trajectory import FixedPoint
from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.runtime.controller import check_state
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import tool_points

FAST = ["--duration", "0.2", "--turns", "0.05", "--no-progress"]


def _controller(robot, offset=(0.0, 0.0, 0.0)) -> Controller:
    p_r, p_t, _ = tool_points(robot, PANDA_READY_Q)
    stack = TaskStack([RCM(FixedPoint(0.5 * (p_r + p_t) + np.asarray(offset))), TipTracking(FixedPoint(p_t)),
                       NullSpaceImpedance()])
    return Controller(robot, stack)


@pytest.mark.parametrize(
    ("q", "dq", "t", "match"),
    [(list(PANDA_READY_Q), np.zeros(7), 0.0, "q must be a numpy array"),
     (PANDA_READY_Q, [0.0] * 7, 0.0, "dq must be a numpy array"),
     (np.full(7, np.nan), np.zeros(7), 0.0, "q contains NaN or inf"),
     (PANDA_READY_Q, np.array([0, 0, np.inf, 0, 0, 0, 0.0]), 0.0, "dq contains NaN or inf"),
     (PANDA_READY_Q, np.zeros(7), float("nan"), "t must be a finite time"),
     (PANDA_READY_Q, np.zeros(7), None, "t must be a finite time"),
     (PANDA_READY_Q.astype(complex), np.zeros(7), 0.0, "q must be a numpy array of real numbers, got dtype complex"),
     (PANDA_READY_Q, np.zeros(7).astype(str), 0.0, "dq must be a numpy array of real numbers, got dtype <U"),
     (PANDA_READY_Q, np.zeros(7), True, "t must be a finite time")],
)
def test_controller_state_is_checked(robot, q, dq, t, match):
    ctrl = _controller(robot)
    ctrl.reset(PANDA_READY_Q)
    with pytest.raises(InvalidInputError, match=match):
        ctrl.step(q, dq, t)


@pytest.mark.parametrize(
    ("q", "dq", "t"),
    [(np.full(7, 1e308), np.full(7, -1e308), 0.0),  # finite, but their sums overflow
     (PANDA_READY_Q.astype(np.float32), np.zeros(7, dtype=np.float32), np.float64(0.5)),
     (np.zeros(7, dtype=int), np.zeros(7), 2)],
)
def test_controller_state_guard_accepts_every_finite_state(q, dq, t):
    """The guard's fast path (float64 arrays, float t, finite sum) hands every other valid input to
    the full checks, which accept it."""
    check_state(7, q, dq, t)
    with pytest.raises(InvalidInputError, match="q contains NaN or inf"):
        check_state(7, np.where(np.arange(7) == 3, np.nan, q), dq, t)


@pytest.mark.parametrize(
    "trocar",
    [lambda t: (np.zeros(2), np.zeros(3), np.zeros(3)), lambda t: (np.zeros(3), np.zeros(3)),
     lambda t: np.zeros(3), lambda t: (np.zeros(3), np.zeros((3, 1)), np.zeros(3)),
     lambda t: (np.zeros(3), np.zeros(3), np.full(3, np.nan))],
)
def test_trocar_callable_with_wrong_shapes(robot, trocar):
    p_t = tool_points(robot, PANDA_READY_Q)[1]
    with pytest.raises(InvalidInputError, match=r"rcm: trocar\(t\) must return"):
        Controller(robot, TaskStack([RCM(trocar), TipTracking(FixedPoint(p_t))]))


def test_unknown_qp_option_names_it():
    with pytest.raises(InvalidInputError, match=r"unknown QP option .*'max_iters'"):
        make_backend("qp", solver="daqp", max_iters=10)


@pytest.mark.parametrize(("kwargs", "match"), [({"dt": 0.0}, "dt must be"), ({"dt": float("inf")}, "dt must be"),
                                               ({"duration": float("inf")}, "duration must be positive and finite"),
                                               ({"duration": 1e-5}, "shorter than one control period")])
def test_scenario_timing(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        SpiralScenario(**kwargs)


@pytest.mark.parametrize("duration", ["1e-5", "inf"])
def test_cli_duration(tmp_path, capsys, duration):
    assert main(["run", "spiral", "--duration", duration, "--out", str(tmp_path), "--no-progress"]) == 2
    assert "duration" in capsys.readouterr().err


def test_trocar_off_the_shaft_through_the_controller_api(robot):
    ctrl = _controller(robot, offset=np.array([0.1, 0.0, 0.0]))
    with pytest.raises(InvalidInputError, match=r"rcm: trocar .* mm off the shaft"):
        ctrl.reset(PANDA_READY_Q)
    _controller(robot).reset(PANDA_READY_Q)  # on the shaft: accepted


def test_unwritable_out_is_refused_before_the_simulation(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setattr("rcmqp.app.experiments.spiral.run_and_write", lambda *a, **k: pytest.fail("simulation started"))
    assert main(["run", "spiral", "--out", str(blocker / "out"), *FAST]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["table", "--out", str(blocker / "out"), *FAST]) == 2
    assert "--out" in capsys.readouterr().err


def test_failed_json_write_leaves_no_temporary_file(tmp_path):
    with pytest.raises(TypeError):
        write_json(tmp_path / "metrics.json", {"not json": object()})
    assert list(tmp_path.iterdir()) == []


def test_json_is_strict_with_non_finite_numbers_as_null(tmp_path):
    """Strict readers (jq, JavaScript) refuse NaN and Infinity: a metric without a value (NaN, inf) is written null."""
    write_json(tmp_path / "metrics.json", {"alpha": float("nan"), "a": [np.inf, 1.5, (np.float64(-np.inf), 2)],
                                           "b": {"c": -0.0, "d": 7}})
    text = (tmp_path / "metrics.json").read_text()
    assert json.loads(text, parse_constant=pytest.fail) == {"alpha": None, "a": [None, 1.5, [None, 2]],
                                                            "b": {"c": -0.0, "d": 7}}


def test_torque_limits_below_gravity_are_refused(robot, tmp_path, capsys):
    with pytest.raises(InvalidInputError, match=r"joint 4 needs 19\.50 N m, limit 15\.66 N m"):
        check_holds_gravity(robot, 0.18 * robot.limits.tau_max, PANDA_READY_Q)
    check_holds_gravity(robot, robot.limits.tau_max, PANDA_READY_Q)
    assert main(["run", "spiral", "--torque-limit-scale", "0.18", "--out", str(tmp_path), *FAST]) == 2
    err = capsys.readouterr().err
    assert "--torque-limit-scale 0.18 cannot hold the arm against gravity" in err and "joint 4" in err


def test_moving_trocar_uses_the_given_motion(tmp_path):
    out = tmp_path / "mt"
    assert main(["run", "moving-trocar", "--trocar-amplitude", "0.06", "--trocar-frequency", "0.5", "--out", str(out),
                 *FAST]) == 0
    metrics = json.loads((out / "moving_alpha0.25" / "metrics.json").read_text())
    assert metrics["trocar_amplitude_m"] == 0.06 and metrics["trocar_frequency_hz"] == 0.5
    runs = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert runs == ["moving_alpha0.25", "moving_alpha0.25_no_feedforward"]


def test_insertion_runs_only_the_given_alpha(tmp_path, capsys):
    out = tmp_path / "ins"
    assert main(["run", "insertion", "--alpha", "0.5", "--out", str(out), *FAST]) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["b_alpha0.50"]
    assert main(["run", "insertion", "--alpha", "0.4", "--out", str(tmp_path / "x"), *FAST]) == 0
    assert sorted(p.name for p in (tmp_path / "x").iterdir() if p.is_dir()) == ["alpha0.40_alpha0.40"]


@pytest.mark.parametrize(("argv", "match"), [
    (["table", "--alpha", "0.5"], "--alpha"),
    (["run", "insertion", "--trocar-amplitude", "0.01"], "--trocar-amplitude"),
    (["run", "moving-trocar", "--alpha", "0.5"], "--alpha"),
])
def test_options_an_experiment_cannot_use_are_refused(tmp_path, capsys, argv, match):
    assert main([*argv, "--out", str(tmp_path), *FAST]) == 2
    assert match in capsys.readouterr().err


def _stub_experiments(monkeypatch) -> list[str]:
    """Every experiment's run replaced by one that notes its name: the command's checks run, no simulation."""
    from dataclasses import replace

    from rcmqp.app.experiments import EXPERIMENTS
    from rcmqp.app.experiments.base import Outcome

    started = []
    for name, experiment in EXPERIMENTS.items():
        monkeypatch.setitem(EXPERIMENTS, name, replace(
            experiment, run=lambda setup, name=name: started.append(name) or Outcome({}, "")))
    return started


@pytest.mark.parametrize(("argv", "option"), [
    (["run", "spiral", "--with-observer"], "--with-observer"),  # the spiral runs without the observer
    (["run", "spiral", "--no-noise"], "--no-noise"),  # ... and without realism
    (["run", "spiral", "--seed", "3"], "--seed"),
    (["run", "spiral", "--push-force", "3"], "--push-force"),
    (["run", "spiral", "--d-min", "0.02"], "--d-min"),  # a platform option
    (["run", "insertion", "--robots", "panda,ur5,panda"], "--robots"),
    (["run", "insertion", "--observer-gain", "50"], "--observer-gain without --with-observer"),
    (["run", "insertion", "--push-force", "3"], "--push-force"),
    (["table", "--push-force", "3"], "--push-force"),
    (["run", "flange-push", "--with-observer"], "--with-observer"),  # it runs without and with the observer
    (["run", "nullspace-push", "--observer-gain", "50"], "--observer-gain"),
    (["run", "hand-guide", "--with-observer"], "--with-observer"),
    (["run", "platform", "--no-friction"], "--no-friction"),  # its realism is --realism
    (["run", "platform", "--camera", "closeup"], "--camera"),
    (["run", "platform", "--turns", "2"], "--turns"),
    (["run", "platform", "--tank"], "--tank"),
    (["run", "energy-release", "--no-delay"], "--no-delay"),  # it runs the ideal arm
    (["run", "energy-release", "--turns", "2"], "--turns"),
])
def test_options_an_experiment_ignores_are_refused(tmp_path, capsys, monkeypatch, argv, option):
    started = _stub_experiments(monkeypatch)
    assert main([*argv, "--out", str(tmp_path), "--no-progress"]) == 2
    assert f"does not take {option}" in capsys.readouterr().err and not started


@pytest.mark.parametrize("argv", [
    ["run", "insertion", "--with-observer", "--observer-gain", "50", "--no-noise", "--seed", "3"],
    ["run", "moving-trocar", "--with-observer", "--ideal"],
    ["table", "--with-observer", "--observer-gain", "50", "--no-delay"],
    ["run", "flange-push", "--observer-gain", "50", "--push-force", "3", "--no-friction"],
    ["run", "nullspace-push", "--push-force", "3", "--no-mismatch"],
    ["run", "hand-guide", "--observer-gain", "300", "--push-force", "3", "--no-rate-limit"],
    ["run", "platform", "--realism", "--d-min", "0.02", "--pan", "0.01", "--robots", "panda,panda,panda"],
    ["run", "energy-tank", "--with-observer", "--tank", "0.1,0.2,1"],
    ["run", "energy-release", "--with-observer"],
    ["run", "spiral", "--camera", "closeup", "--tank"],
])
def test_options_an_experiment_reads_are_taken(tmp_path, capsys, monkeypatch, argv):
    started = _stub_experiments(monkeypatch)
    assert main([*argv, "--out", str(tmp_path), "--no-progress"]) == 0, capsys.readouterr().err
    assert started == [argv[1] if argv[0] == "run" else "table"]
