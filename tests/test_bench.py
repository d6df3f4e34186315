"""The bench's bookkeeping: replayed steps compute the controllers' torques, the per-state best of several
replays removes noise that hits one replay only, and the targets are judged as stated."""

import numpy as np
import pinocchio as pin
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.bench import suite
from rcmqp.bench.suite import CASES, Replay, States, four_level_stack, judged, markdown, summary, time_steps, timed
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


def test_replay_times_every_step_and_keeps_the_commands(spiral_states):
    scenario, states = spiral_states
    robot = scenario.robot()
    timed_runs = {}
    for backend in (ClosedForm(), CompiledClosedForm()):
        ctrl = Controller(robot, scenario.stack(robot), backend)
        ctrl.reset(scenario.q0)
        timed_runs[backend.name] = time_steps(ctrl, states)
    numpy_run, compiled_run = timed_runs["closed-form"], timed_runs["closed-form-compiled"]
    assert numpy_run.tau.shape == (len(states), 7) and len(numpy_run.status) == len(states)
    assert (numpy_run.step > 0).all() and (numpy_run.t0 > 0).all()
    # each replayed command and status is the one a fresh controller gives at that state
    ctrl = Controller(robot, scenario.stack(robot), ClosedForm())
    ctrl.reset(scenario.q0)
    direct, statuses = [], []
    for q, dq, t in zip(states.q, states.dq, states.t, strict=True):
        direct.append(ctrl.command(q, dq, t))
        statuses.append(ctrl.backend.status)
    np.testing.assert_array_equal(numpy_run.tau, direct)
    assert numpy_run.status == statuses
    # two independent evaluations of the same law on the replayed states (round-off of ~1e3 flops)
    scale = np.abs(numpy_run.tau).max()
    np.testing.assert_allclose(compiled_run.tau, numpy_run.tau, rtol=0, atol=1e-10 * scale)


def test_a_failing_backend_is_recorded_not_raised(spiral_states):
    scenario, states = spiral_states
    robot = scenario.robot()
    entry = timed(robot, scenario.stack(robot), "qp-no-such-solver", None, states, scenario.q0, 1)
    assert entry["error"].startswith("InvalidInputError: unknown backend 'qp-no-such-solver'")


def _replay(step: np.ndarray, t0: np.ndarray, tau: np.ndarray) -> Replay:
    return Replay(step, t0, tau, ["ok"] * len(step))


def test_the_best_of_replays_drops_noise_of_one_replay_but_keeps_slow_states():
    n = 1000
    base, t0 = np.full(n, 10.0), np.full(n, 4.0)
    tau = np.zeros((n, 7))
    first, second = base.copy(), base.copy()
    first[:30] = 100.0          # machine noise: slow in one replay only
    second[30:60] = 100.0
    clean = summary([_replay(first, t0, tau), _replay(second, t0, tau)], 4.0)
    assert clean["median_over_T0"] == pytest.approx(2.5) and clean["p99_over_T0"] == pytest.approx(25.0)
    assert clean["best_p99_over_T0"] == pytest.approx(2.5)
    assert clean["torque_spread_nm"] == 0.0 and clean["max_torque_diff_nm"] is None
    first[500:520] = second[500:520] = 50.0  # 2 % of the states slow in every replay: their own cost
    slow = summary([_replay(first, t0, tau), _replay(second, t0, tau + 1e-3)], 4.0, _replay(base, t0, tau - 2e-3))
    assert slow["best_p99_over_T0"] == pytest.approx(12.5)
    assert slow["torque_spread_nm"] == pytest.approx(1e-3) and slow["max_torque_diff_nm"] == pytest.approx(2e-3)


def test_the_ratios_are_to_the_t0_timed_alone_and_the_one_next_to_the_step_is_a_second_column():
    n = 200
    step, next_to = np.full(n, 12.0), np.full(n, 6.0)  # a heavy step inflates the T0 timed beside it
    entry = summary([_replay(step, next_to, np.zeros((n, 7)))], 3.0)
    assert entry["T0_us"] == 3.0 and entry["median_over_T0"] == 4.0 and entry["p99_over_T0"] == 4.0
    assert entry["best_p99_over_T0"] == 4.0
    assert entry["T0_next_us"] == 6.0 and entry["median_over_T0_next"] == 2.0


def test_t0_alone_times_computeAllTerms_on_each_state_and_brackets_the_replays(spiral_states, monkeypatch):
    scenario, states = spiral_states
    model, seen = scenario.robot().model, []
    monkeypatch.setattr(pin, "computeAllTerms", lambda m, d, q, dq: seen.append((q, dq)))
    times = suite.alone_t0(model, states, passes=2)
    assert times.shape == (2 * len(states),) and np.all(times >= 0)
    np.testing.assert_array_equal(np.array(seen), np.stack([np.tile(states.q, (2, 1)), np.tile(states.dq, (2, 1))], 1))
    seen.clear()
    order = []
    runs, t0 = suite.bracketed(model, [states, states], lambda: order.append(len(seen)) or "runs")
    assert runs == "runs" and order == [2 * 3 * len(states)] and len(seen) == 4 * 3 * len(states)
    assert t0["us"] >= 0 and set(t0) == {"us", "before_us", "after_us"}


def test_targets_are_judged_each_on_its_side():
    row = {"states": "all bind", "stack": "paper", "backend": "qp-compiled-daqp", "median_over_T0": 4.9,
           "p99_over_T0": 9.0, "best_p99_over_T0": 7.5, "targets": {"median": 5.0, "p99": 8.0}}
    result = {"replays": [row, {"states": "spiral", "stack": "paper", "backend": "x", "error": "E: no",
                                "targets": {"median": 2.4}}],
              "closed_loop": {"compiled closed form, spiral 20 s": {"realtime_factor": 39.0}}}
    median, p99, rtf = judged(result)
    assert median["met"] and median["value"] == 4.9 and median["target"] == 5.0
    assert not p99["met"] and p99["best_met"] and p99["best"] == 7.5
    assert rtf["larger"] and not rtf["met"]  # larger is better: 39 < 40


def test_the_bench_times_the_three_state_sets_with_the_stated_targets():
    targets = {(s, b): t for s, stack, b, t in CASES if stack == "paper"}
    assert targets["spiral", "closed-form-compiled"] == {"median": 2.4}
    assert targets["spiral", "qp-compiled-daqp"] == {"median": 3.6}
    assert targets["all bind", "qp-compiled-daqp"] == {"median": 5.0, "p99": 8.0}
    assert {("tightened", "qp-daqp"), ("tightened", "qp-compiled-daqp"), ("all bind", "qp-daqp")} <= set(targets)


def test_the_report_points_to_the_solver_comparison():
    entry = summary([_replay(np.full(200, 10.0), np.full(200, 4.0), np.zeros((200, 7)))], 4.0)
    result = {"machine": {"cpu": "c", "cores": 2, "platform": "p", "python": "3", "packages": {},
                          "load_average_at_start": [0.1, 0.2, 0.3]}, "wall_time_s": 1.0,
              "states": {name: {"count": 200, "t_from_s": 2.0} for name in ("spiral", "tightened", "all bind")},
              "replays": [{"states": "spiral", "stack": "paper", "backend": "closed-form"} | entry,
                          {"states": "spiral", "stack": "paper", "backend": "qp-x", "error": "E: no"}],
              "closed_loop": {"c": {"steps": 10, "wall_time_s": 0.1, "realtime_factor": 0.1, "stop_reason": None}},
              "scaling": [], "targets": []}
    text = markdown(result)
    assert "| spiral | paper | closed-form | 4.00 | 10.0 | 2.50 | 2.50 |" in text
    assert "| spiral | paper | qp-x | error: E: no |" in text and "`rcmqp qp-export --out DIR`" in text


def test_four_level_stack_names_an_unknown_third_level():
    scenario = SpiralScenario()
    with pytest.raises(InvalidInputError, match="third must be 'elbow' or 'roll', got 'wrist'"):
        four_level_stack(scenario.robot(), scenario, "wrist")
