"""The bench's bookkeeping: replayed steps compute the controllers' torques, the per-state best of
several passes removes noise that hits one pass only, and the targets are judged as stated."""

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.bench.suite import TARGETS, States, StepTimes, best_of_passes, four_level_stack, ratios, time_steps
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm


@pytest.fixture(scope="module")
def spiral_states():
    scenario = SpiralScenario(duration=3.0)
    rng = np.random.default_rng(3)
    count = 40
    q = scenario.q0 + 0.05 * rng.standard_normal((count, 7))
    dq = 0.2 * rng.standard_normal((count, 7))
    return scenario, States(q, dq, 2.0 + scenario.dt * np.arange(count))


def test_replay_times_every_part_and_keeps_the_torques(spiral_states):
    scenario, states = spiral_states
    robot = scenario.robot()
    timed = {}
    for backend in (ClosedForm(), CompiledClosedForm()):
        ctrl = Controller(robot, scenario.stack(robot), backend)
        ctrl.reset(scenario.q0)
        timed[backend.name] = time_steps(ctrl, states, progress=False)
    numpy_run, compiled_run = timed["closed-form"], timed["closed-form-compiled"]
    assert numpy_run.tau.shape == (len(states), 7) and len(numpy_run.status) == len(states)
    assert (numpy_run.terms > 0).all() and (numpy_run.assembly > 0).all() and (numpy_run.solve > 0).all()
    assert (numpy_run.compute_all_terms > 0).all()
    # the compiled step is timed whole ("solve"): its terms and assembly parts are zero
    assert (compiled_run.terms == 0).all() and (compiled_run.solve > 0).all()
    # two independent evaluations of the same law on the replayed states (round-off of ~1e3 flops)
    scale = np.abs(numpy_run.tau).max()
    np.testing.assert_allclose(compiled_run.tau, numpy_run.tau, rtol=0, atol=1e-10 * scale)


def _times(step: np.ndarray, t0: np.ndarray, tau: np.ndarray) -> StepTimes:
    zeros = np.zeros_like(step)
    return StepTimes(zeros, zeros, step, tau, ["ok"] * len(step), np.zeros(len(step), bool), t0)


def test_best_of_passes_drops_noise_of_one_pass_but_keeps_slow_states():
    n = 1000
    base, t0 = np.full(n, 10.0), np.full(n, 4.0)
    tau = np.zeros((n, 7))
    first, second = base.copy(), base.copy()
    first[:30] = 100.0          # machine noise: slow in one pass only
    second[30:60] = 100.0
    clean = best_of_passes([_times(first, t0, tau), _times(second, t0, tau)])
    assert clean["best_p99_over_median"] == pytest.approx(1.0)
    assert clean["torque_spread"] == 0.0
    first[500:520] = second[500:520] = 50.0  # 2 % of the states slow in every pass: their own cost
    slow = best_of_passes([_times(first, t0, tau), _times(second, t0, tau + 1e-3)])
    assert slow["best_p99_over_median"] == pytest.approx(5.0)
    assert slow["torque_spread"] == pytest.approx(1e-3)


def test_ratios_judge_each_target_on_its_side():
    stack_entry = {"step_over_T0": 2.4, "p99_over_median": 2.6, "T0_p99_over_median": 2.2,
                   "best_p99_over_median": 1.4, "T0_best_p99_over_median": 1.1}
    result = {
        "T0_standalone_us": 4.0,
        "backends": {
            "closed-form": {"step_median_us": 64.0, "T0_us": 4.0, "step_over_T0": 16.0},
            "closed-form-compiled": {"step_median_us": 8.0, "T0_us": 4.0, "step_over_T0": 2.0,
                                     "p99_over_median": 1.5, "T0_p99_over_median": 1.3, "sim_realtime_factor": 39.0},
        },
        "stacks": [{"stack": "paper", "closed-form-compiled": stack_entry}],
    }
    out = ratios(result)
    assert out["closed_form_step_over_T0"]["value"] == 16.0 and not out["closed_form_step_over_T0"]["met"]
    assert out["compiled_closed_form_step_over_T0"]["met"]
    rtf = out["compiled_closed_form_sim_realtime_factor"]
    assert rtf["target"] == TARGETS["compiled_sim_realtime_factor"] and not rtf["met"]  # larger is better: 39 < 40
    p99 = out["paper: closed-form-compiled p99/median"]
    assert not p99["met"] and p99["best_met"] and p99["best"] == 1.4


def test_four_level_stack_names_an_unknown_third_level():
    scenario = SpiralScenario()
    with pytest.raises(InvalidInputError, match="third must be 'elbow' or 'roll', got 'wrist'"):
        four_level_stack(scenario.robot(), scenario, "wrist")
