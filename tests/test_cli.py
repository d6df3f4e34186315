"""The command line writes the promised files and keys; errors exit with a message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.experiments import EXPERIMENTS
from rcmqp.app.experiments.common import CASE_ALPHA, case_dir
from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError

METRIC_KEYS = (
    "tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "rcm_residual_max_abs_m", "torque_mean_abs_nm",
    "torque_peak_nm", "torque_sum_abs_nm", "torque_rate_mean_abs_nm_s", "steps", "wall_time_s",
    "control_step_median_us", "controller", "alpha",
)


def test_run_spiral_writes_metrics_log_plots(tmp_path):
    out = tmp_path / "run"
    code = main(["run", "spiral", "--alpha", "0.25", "--duration", "1.0", "--turns", "1", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics, key
    assert metrics["steps"] == 1000 and metrics["alpha"] == 0.25
    assert len(metrics["tip_error_mean_abs_m"]) == 3 and len(metrics["rcm_residual_mean_abs_m"]) == 2
    log = np.load(out / "log.npz")
    assert log["tau"].shape == (1000, 7)
    for name in ("tip_error.png", "rcm_residual.png", "torques.png", "overview.png", "table.md"):
        assert (out / name).stat().st_size > 0, name


def test_run_reports_bad_parameter(tmp_path, capsys):
    code = main(["run", "spiral", "--alpha", "1.5", "--out", str(tmp_path), "--no-progress"])
    assert code == 2
    assert "alpha" in capsys.readouterr().err


def test_robot_dry_run_takes_controller_options(tmp_path):
    out = tmp_path / "dry"
    code = main(["robot", "--dry-run", "--no-pace", "--duration", "0.3", "--turns", "0.3", "--ramp-time", "0",
                 "--backend", "compiled",
                 "--out", str(out), "--no-progress"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["controller"] == "closed-form-compiled" and metrics["steps"] == 300


def test_robot_refuses_another_arm_on_the_fr3(capsys):
    assert main(["robot", "--ip", "192.0.2.1", "--robot", "ur5", "--duration", "1"]) == 2
    assert "drives a Franka FR3" in capsys.readouterr().err


def test_run_platform_writes_per_arm_results(tmp_path):
    """The three-arm run with the closed form (no clearance: it takes no inequality rows)."""
    assert main(["run", "platform", "--duration", "4", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    metrics = summary["without_clearance"]
    assert metrics["clearance_task"] is False
    for arm in ("endoscope", "left", "right"):
        assert (tmp_path / "without_clearance" / f"{arm}.png").is_file()
        assert metrics[f"{arm}/sim_trocar_to_shaft_max_m"] < 1e-5
    assert "| left |" in (tmp_path / "summary.md").read_text()


STIFF_TISSUE = 1e14
"""Trocar tissue [N/m] far stiffer than the command line allows: 4 mm off the shaft at the start, its 4e11 N make
MuJoCo's first step unstable, a stop before any step is logged."""
STOP_AT_ZERO = ["--duration", "0.3", "--trocar-offset", "0.004", "--no-progress"]


def _stiff_tissue(monkeypatch) -> None:
    from dataclasses import replace

    from rcmqp.cli import options

    real = options.scenario_from
    monkeypatch.setattr(options, "scenario_from", lambda args: replace(real(args), tissue_stiffness=STIFF_TISSUE))


def test_a_run_stopped_before_its_first_step_keeps_its_stop(tmp_path, monkeypatch, capsys):
    _stiff_tissue(monkeypatch)
    out = tmp_path / "spiral"
    assert main(["run", "spiral", *STOP_AT_ZERO, "--out", str(out)]) == 3
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["steps"], metrics["stop_step"], metrics["tip_error_mean_abs_m"]) == (0, 0, None)
    assert metrics["stop_reason"].startswith("simulation unstable at step 0") and "run" in metrics
    log = np.load(out / "log.npz")
    assert len(log["t"]) == 0 and str(log["stop_reason"]) == metrics["stop_reason"]
    assert "| spiral | — | — |" in (out / "table.md").read_text()
    assert "safety stop in spiral at step 0: simulation unstable" in capsys.readouterr().err


def test_compare_notes_the_demand_warnings_and_the_stops(tmp_path, monkeypatch):
    """A 0.3 s spiral is warned of (its demand exceeds the limits) and stops at step 0: both in comparison.md."""
    _stiff_tissue(monkeypatch)
    assert main(["compare", "spiral", "--controllers", "P,Z", *STOP_AT_ZERO, "--out", str(tmp_path)]) == 3
    notes = (tmp_path / "comparison.md").read_text().partition("**Notes**")[2]
    for name in ("P", "Z"):
        assert f"- {name}: warning: at the start pose the reference demands" in notes
        assert f"- {name}: safety stop at step 0: simulation unstable" in notes
    assert json.loads((tmp_path / "comparison.json").read_text())["Z"]["steps"] == 0


def test_an_experiment_s_cases_stopped_at_step_zero_are_stopped_not_failed(tmp_path, monkeypatch):
    _stiff_tissue(monkeypatch)
    assert main(["run", "insertion", *STOP_AT_ZERO, "--out", str(tmp_path)]) == 3
    summary = (tmp_path / "summary.md").read_text()
    assert "a — safety stop at step 0" in summary  # Table I's row
    for case in "abc":
        assert f"- {case}: failed" not in summary
        assert f"- {case}: safety stop at step 0: simulation unstable" in summary
        assert json.loads((tmp_path / case_dir(case, CASE_ALPHA[case]) / "metrics.json").read_text())["steps"] == 0
    assert "failed_cases" not in json.loads((tmp_path / "summary.json").read_text())


def test_an_experiment_s_printed_report_names_each_stop(tmp_path, monkeypatch, capsys):
    """A run stopped before its first step: its stop in the report, its errors None (not 0)."""
    _stiff_tissue(monkeypatch)
    assert main(["run", "flange-push", *STOP_AT_ZERO, "--out", str(tmp_path)]) == 3
    report = json.loads(capsys.readouterr().out.rpartition("\nwrote ")[0])
    for run in ("without_observer", "with_observer"):
        assert report[run]["stopped"].startswith("at step 0: simulation unstable at step 0")
        assert (report[run]["tip_error_mean_abs_mm"], report[run]["rcm_residual_max_abs_mm"]) == (None, None)


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_experiment_stopped_at_its_first_steps_exits_3_with_its_outputs(tmp_path, monkeypatch, name):
    _stiff_tissue(monkeypatch)
    stop = STOP_AT_ZERO if name != "platform" else ["--duration", "0.3", "--no-progress"]  # it has no --trocar-offset
    assert main([*(["table"] if name == "table" else ["run", name]), *stop, "--out", str(tmp_path)]) == 3
    stops = [json.loads(p.read_text())["stop_step"] for p in tmp_path.rglob("metrics.json")]
    assert stops and None not in stops
    assert not [p for p in tmp_path.rglob("summary.md") if ": failed," in p.read_text()]


def test_a_robot_session_stopped_before_its_first_step_keeps_its_stop(tmp_path, monkeypatch):
    """The dry run's twin unstable at its first step: exit 3, metrics.json with the stop at step 0."""
    from dataclasses import replace

    from rcmqp.cli import robot

    real = robot.scenario_from
    monkeypatch.setattr(robot, "scenario_from", lambda args: replace(real(args), tissue_stiffness=STIFF_TISSUE))
    out = tmp_path / "session"
    args = ["robot", "--dry-run", "--no-pace", "--ramp-time", "0", *STOP_AT_ZERO, "--out", str(out)]
    assert main(args) == 3
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["steps"], metrics["stop_step"]) == (0, 0)
    assert metrics["stop_reason"].startswith("simulation unstable at step 0")


def _ctrl_c_at_step(monkeypatch, step: int, error: BaseException | None = None) -> None:
    """Ctrl-C (or ``error``) arrives during the simulation's ``step``-th step (counted over the whole command)."""
    from rcmqp.sim.simulation import Simulation

    real, calls = Simulation.step, [0]

    def step_or_interrupt(self, command):
        calls[0] += 1
        if calls[0] == step:
            raise error or KeyboardInterrupt()
        return real(self, command)

    monkeypatch.setattr(Simulation, "step", step_or_interrupt)


def _interrupted(argv: list[str]) -> int:
    """The exit code of ``rcmqp ARGV`` when Ctrl-C arrives during it (a Ctrl-C out of the command fails the test)."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C came out of the command as a KeyboardInterrupt")


def test_ctrl_c_keeps_what_ran_and_exits_130(tmp_path, monkeypatch, capsys):
    """Ctrl-C during a run writes its log and metrics up to the interruption, then the command ends with one line."""
    _ctrl_c_at_step(monkeypatch, 300)
    out = tmp_path / "spiral"
    assert _interrupted(["run", "spiral", "--duration", "1", "--out", str(out), "--no-progress"]) == 130
    assert capsys.readouterr().err.splitlines()[-1] == "rcmqp: interrupted"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 299 and metrics["stop_reason"] == "interrupted (Ctrl-C)" and "run" in metrics
    assert len(np.load(out / "log.npz")["t"]) == 299 and (out / "tip_error.png").is_file()


def test_ctrl_c_in_an_experiment_keeps_the_cases_run_and_the_one_it_stopped(tmp_path, monkeypatch):
    _ctrl_c_at_step(monkeypatch, 200 + 300)  # case a ran its 300 steps, b is interrupted at its 200th, c never runs
    argv = ["run", "insertion", "--duration", "0.3", "--turns", "0.05", "--out", str(tmp_path), "--no-progress"]
    assert _interrupted(argv) == 130
    a, b = (json.loads((tmp_path / case_dir(c, CASE_ALPHA[c]) / "metrics.json").read_text()) for c in "ab")
    assert (a["steps"], a["stop_reason"]) == (300, None)
    assert (b["steps"], b["stop_reason"]) == (199, "interrupted (Ctrl-C)")
    assert not (tmp_path / case_dir("c", CASE_ALPHA["c"])).exists()


@pytest.mark.parametrize("error", [InvalidInputError("the arm broke"), ZeroDivisionError("the arm broke")])
def test_an_error_in_a_run_keeps_what_ran(tmp_path, monkeypatch, capsys, error):
    """An error in the middle of a run writes its log and metrics up to it (the stop names the error); then an rcmqp
    error ends the command with one line, a bug is raised; in an experiment, the cases after it still run."""
    _ctrl_c_at_step(monkeypatch, 300, error)
    argv = ["run", "spiral", "--duration", "1", "--out", str(tmp_path / "spiral"), "--no-progress"]
    if isinstance(error, ZeroDivisionError):
        with pytest.raises(ZeroDivisionError):
            main(argv)
    else:
        assert main(argv) == 2 and capsys.readouterr().err.splitlines()[-1] == "rcmqp: error: the arm broke"
    metrics = json.loads((tmp_path / "spiral" / "metrics.json").read_text())
    assert (metrics["steps"], metrics["stop_reason"]) == (299, f"{type(error).__name__}: the arm broke")
    assert "run" in metrics and len(np.load(tmp_path / "spiral" / "log.npz")["t"]) == 299
    monkeypatch.undo()
    _ctrl_c_at_step(monkeypatch, 200 + 300, error)  # case a runs its 300 steps, b fails at its 200th, c runs
    argv = ["run", "insertion", "--duration", "0.3", "--turns", "0.05", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 2
    a, b, c = (json.loads((tmp_path / case_dir(k, CASE_ALPHA[k]) / "metrics.json").read_text()) for k in "abc")
    assert [m["steps"] for m in (a, b, c)] == [300, 199, 300] and b["stop_reason"] == metrics["stop_reason"]
