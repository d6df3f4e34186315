"""Summary metrics on synthetic logs with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.formulation.problem import Problem
from rcmqp.runtime.metrics import joint_limit_figures, limit_violations, summarize
from rcmqp.solvers.base import Backend

DT = 1e-3


def _log(steps: int = 1000, n: int = 2) -> dict[str, np.ndarray]:
    t = np.arange(steps) * DT
    return {
        "t": t,
        "tau": np.zeros((steps, n)),
        "gravity": np.zeros((steps, n)),
        "tip_task": np.array("tip"), "error:tip": np.tile([0.001, -0.002, 0.0], (steps, 1)),
        "rcm_task": np.array("rcm"), "error:rcm": np.tile([0.0001, 0.0], (steps, 1)),
        "compute_time": np.full(steps, 50e-6),
        "status": np.array(["ok"] * steps),
        "constraint_acc_error": np.full((steps, 2), np.nan),
        "task_acc_error": np.full((steps, 3), np.nan),
    }


def test_high_frequency_energy_separates_slow_and_fast_signals():
    t = np.arange(4000) * DT
    slow = np.sin(2 * np.pi * 1.0 * t)[:, None]
    fast = np.sin(2 * np.pi * 100.0 * t)[:, None]
    share = {name: summarize({**_log(4000, 1), "tau": tau}, DT, 0.0, "x", 0.5)["torque_high_frequency_energy"]
             for name, tau in (("slow", slow), ("fast", fast), ("both", slow + fast))}
    assert share["slow"] < 1e-3
    assert share["fast"] > 0.999
    assert share["both"] == pytest.approx(0.5, abs=1e-3)


def test_metrics_of_blocks_of_the_default_size_are_the_whole_log_s():
    """A 100 000-step log (three segments of the spectrum) in the blocks a file is read in: every metric the
    whole log's, exact but for sums (numpy adds the rows one by one, the blocks' sums in another order: relative
    round-off below steps x eps)."""
    from rcmqp.runtime.logfile import READ_BLOCK

    steps = 100_000
    rng = np.random.default_rng(0)
    log = _log(steps, 2)
    t = log["t"]
    log["tau"] = np.c_[np.sin(2 * np.pi * 0.2 * t), np.cos(2 * np.pi * 30 * t)] + 0.01 * rng.standard_normal((steps, 2))
    log["compute_time"] = rng.uniform(20e-6, 80e-6, steps)
    log["error:tip"] = rng.normal(0.0, 1e-3, (steps, 3))
    blocks = [{k: v[i:i + READ_BLOCK] if v.ndim else v for k, v in log.items()} for i in range(0, steps, READ_BLOCK)]
    one, many = summarize(log, DT, 0.0, "x", 0.5), summarize(iter(blocks), DT, 0.0, "x", 0.5)
    assert len(blocks) == 4 and many.keys() == one.keys()
    sums = {"tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_mean_abs_nm", "torque_mean_abs_per_joint_nm",
            "torque_sum_abs_nm", "torque_rate_mean_abs_nm_s", "control_step_median_us", "control_step_p99_us"}
    for key in one.keys() - sums:
        assert many[key] == one[key], key
    for key in sums:
        np.testing.assert_allclose(many[key], one[key], rtol=steps * np.finfo(float).eps, err_msg=key)
    assert 0.3 < one["torque_high_frequency_energy"] < 0.7


def test_summary_of_known_signals():
    log = _log()
    log["tau"][:, 0] = np.linspace(0.0, 1.0, 1000)  # a ramp of 1 N m over 0.999 s
    m = summarize(log, DT, wall_time=2.0, controller="x", alpha=0.5)
    assert m["tip_error_mean_abs_m"] == pytest.approx([0.001, 0.002, 0.0])
    assert m["rcm_residual_max_abs_m"] == pytest.approx(1e-4)
    assert m["torque_peak_nm"] == pytest.approx(1.0)
    assert m["torque_rate_max_abs_nm_s"] == pytest.approx(1.0 / 0.999, rel=1e-9)
    assert m["torque_sum_abs_nm"] == pytest.approx(500.0)
    assert m["control_step_median_us"] == pytest.approx(50.0)
    assert m["status_counts"] == {"ok": 1000}
    assert m["constraint_acc_error_max"] is None


def test_limit_violations_use_the_full_torque():
    log = _log(steps=3)
    log["tau"][:, 0] = [0.0, 2.0, 0.5]
    log["gravity"][:, 0] = 9.0
    v = limit_violations(log, DT, tau_max=np.array([10.0, 10.0]), rate_max=np.array([1000.0, 1000.0]))
    assert v["max_torque_limit_violation_nm"] == pytest.approx(1.0)  # 2 + 9 over 10
    assert v["max_torque_rate_violation_nm_s"] == pytest.approx(1000.0)  # 2 N m in 1 ms
    held = limit_violations(_log(), DT, np.ones(2), np.ones(2))
    assert held == {"max_torque_limit_violation_nm": 0.0, "max_torque_rate_violation_nm_s": 0.0}


def test_joint_limit_figures_on_a_known_excursion():
    q_min, q_max, dq_max = np.array([-1.0, -2.0]), np.array([1.0, 2.0]), np.array([2.0, 4.0])
    steps = 100
    log = {"q": np.zeros((steps, 2)), "dq": np.full((steps, 2), 0.5)}
    held = joint_limit_figures(log, q_min, q_max, dq_max)
    assert held == {"max_joint_velocity_ratio": 0.25, "max_joint_position_violation_rad": 0.0}
    log["q"][40] = [0.3, -2.03]  # 3e-2 rad below joint 2's lower limit
    log["q"][41] = [1.01, 0.0]  # 1e-2 rad above joint 1's upper limit
    log["dq"][70] = [-3.0, 1.0]  # joint 1 at 1.5 × its velocity limit
    figures = joint_limit_figures(log, q_min, q_max, dq_max)
    assert figures["max_joint_velocity_ratio"] == pytest.approx(1.5, abs=1e-15)
    assert figures["max_joint_position_violation_rad"] == pytest.approx(0.03, abs=1e-12)


def test_metrics_json_has_the_joint_limit_figures(tmp_path):
    import json

    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.app.session import run_and_write

    run_and_write(SpiralScenario(duration=0.3, turns=0.3), tmp_path, progress=False)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert 0.0 < metrics["max_joint_velocity_ratio"] < 1.0
    assert metrics["max_joint_position_violation_rad"] == 0.0


class _Alternating(Backend):
    """±30 N m on every joint, sign flipping each step (far beyond the FR3's rate limit, and beyond
    the torque limits of joints 5-7)."""

    name = "alternating"

    def solve(self, problem: Problem) -> np.ndarray:
        self.sign = -getattr(self, "sign", 1.0)
        return problem.g + self.sign * 30.0


def test_metrics_count_the_steps_the_safety_layer_changed():
    """Each command of the alternating backend is rate-limited (until the task-space monitor stops
    the run), and some are also clipped: metrics report the safety layer's counts. A QP that
    bounds the command's rate and the torques itself is never changed."""
    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.app.session import simulate
    from rcmqp.solvers.registry import make_backend

    scenario = SpiralScenario(duration=0.05, turns=0.05)
    _, metrics = simulate(scenario, _Alternating(), progress=False)
    assert metrics["steps"] > 10 and metrics["safety_rate_limited_steps"] == metrics["steps"]
    assert 0 < metrics["safety_clipped_steps"] <= metrics["steps"]
    _, metrics = simulate(scenario, make_backend("qp-daqp", robot=scenario.robot()), progress=False)
    assert metrics["steps"] == scenario.steps and metrics["stop_reason"] is None
    assert metrics["safety_rate_limited_steps"] == 0 and metrics["safety_clipped_steps"] == 0


def test_metrics_of_a_log_stopped_before_its_first_step():
    from rcmqp.limits.joint_limits import FR3_LIMITS
    from rcmqp.runtime.log import RunLog

    log = RunLog()
    log.note_stop("simulation unstable at step 0", 0)
    log.close()
    m = summarize(log.arrays(), DT, 0.0, "x", 0.5, FR3_LIMITS)
    assert (m["steps"], m["stop_reason"], m["stop_step"]) == (0, "simulation unstable at step 0", 0)
    none = ("tip_error_mean_abs_m", "rcm_residual_max_abs_m", "torque_mean_abs_nm", "torque_peak_per_joint_nm",
            "torque_rate_max_abs_nm_s", "control_step_median_us")
    assert [m[k] for k in none] == [None] * len(none) and m["status_counts"] == {}
