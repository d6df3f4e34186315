"""The stage walker on scripted stages, the sticky choice, and budgets: a work cap bounds a solver's
iterations, a deadline is opt-in and named."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.qp.budget import ROBOT_DEADLINE, Budget
from rcmqp.solvers.qp.formulation import QPSettings
from rcmqp.solvers.qp.stages import STICKY_RETRY, StickyChoice, plan, walk
from rcmqp.solvers.registry import make_backend


class Script:
    """Scripted stages: ``answers[name]`` is an answer (per level violations) or a failure reason;
    records every attempt (name, held levels)."""

    def __init__(self, answers: dict) -> None:
        self.answers, self.calls = answers, []

    def attempt(self, stage, held, last):
        self.calls.append((stage.name, dict(held)))
        answer = self.answers.get(stage.name, "infeasible")
        return (None, answer) if isinstance(answer, str) else (np.array(answer, dtype=float), "solved")

    def run(self, stages, sticky):
        return walk(stages, self.attempt, lambda x, i: x[i : i + 1], self.nearly_met, sticky)

    @staticmethod
    def nearly_met(x, levels):
        return bool(np.all(np.abs(x[:levels]) < 1e-3))


def names(stages):
    return [s.name for s in stages]


def test_plans_per_mode():
    assert names(plan("weighted", 3)) == ["weighted", "relaxed"]
    assert names(plan("weighted", 3, hard_first=True)) == ["hard", "weighted", "relaxed"]
    assert names(plan("cascade", 3)) == ["hard", "level:1", "level:0", "level:1", "level:2", "fixed", "relaxed"]
    assert names(plan("cascade", 1)) == ["hard", "level:0", "fixed", "relaxed"]


def test_weighted_fails_then_is_skipped_until_the_relaxed_answer_meets_level_1():
    sticky, stages = StickyChoice(), plan("weighted", 2)
    script = Script({"weighted": "infeasible", "relaxed": [0.5, 1.0]})
    out = script.run(stages, sticky)
    assert out.log == [("weighted", "infeasible"), ("relaxed", "solved")] and out.stage.name == "relaxed"
    out = script.run(stages, sticky)  # skipped: the relaxed stage first, level 1 not met: no retry
    assert out.log == [("weighted", "skipped"), ("relaxed", "solved")]
    script.answers = {"weighted": [0.0, 0.2], "relaxed": [0.0, 0.3]}  # level 1 met again
    out = script.run(stages, sticky)
    assert out.log == [("weighted", "skipped"), ("relaxed", "solved"), ("weighted", "solved")]
    assert out.stage.name == "weighted" and out.x[1] == 0.2
    assert script.run(stages, sticky).log == [("weighted", "solved")]


def test_a_skipped_stage_is_retried_every_few_steps_and_a_time_cut_is_not_sticky():
    sticky, stages = StickyChoice(), plan("weighted", 2)
    script = Script({"weighted": "iterations", "relaxed": [0.5, 1.0]})
    tried = [script.run(stages, sticky).log[0] == ("weighted", "iterations") for _ in range(2 * STICKY_RETRY + 1)]
    assert sum(tried) == 3 and tried[0] and tried[STICKY_RETRY] and tried[2 * STICKY_RETRY]
    sticky.reset()
    script.answers["weighted"] = "time"
    assert all(script.run(stages, sticky).log[0] == ("weighted", "time") for _ in range(3))
    off = StickyChoice(enabled=False)
    script.answers["weighted"] = "infeasible"
    assert all(script.run(stages, off).log[0] == ("weighted", "infeasible") for _ in range(3))


def test_a_failed_weighted_stage_makes_the_hard_one_sticky_and_a_weighted_answer_clears_it():
    sticky, stages = StickyChoice(), plan("weighted", 2, hard_first=True)
    script = Script({"hard": "infeasible", "weighted": "infeasible", "relaxed": [0.5, 1.0]})
    script.run(stages, sticky)
    script.answers = {"weighted": [0.0, 0.0], "relaxed": [0.0, 0.0]}
    out = script.run(stages, sticky)  # both skipped; the relaxed answer meets every level: both feasible
    assert out.log == [("hard", "skipped"), ("weighted", "skipped"), ("relaxed", "solved"), ("hard", "infeasible"),
                       ("weighted", "solved")]
    out = script.run(stages, sticky)  # hard still stuck; the weighted answer (level 1 exact) clears it
    assert out.log == [("hard", "skipped"), ("weighted", "solved")]
    assert script.run(stages, sticky).log[0] == ("hard", "infeasible")


def test_cascade_holds_each_level_and_assumes_level_1_exact_first():
    sticky, stages = StickyChoice(), plan("cascade", 2)
    script = Script({"hard": "infeasible", "level:1": [0.0, 0.4], "fixed": [0.0, 0.4]})
    out = script.run(stages, sticky)
    assert [c[0] for c in script.calls] == ["hard", "level:1", "fixed"] and out.stage.name == "fixed"
    assert script.calls[1][1] == {0: None}  # level 1 held exact, unsolved
    assert script.calls[2][1][0] is None and script.calls[2][1][1][0] == 0.4
    # level 2 fails with level 1 assumed exact: level 1 is minimised first, then level 2 with it held
    script = Script({"level:0": [0.3, 0.9], "fixed": "infeasible"})
    answers = iter([(None, "infeasible"), (np.array([0.3, 0.5]), "solved")])

    def attempt(stage, held, last):
        if stage.name == "level:1":
            script.calls.append((stage.name, dict(held)))
            return next(answers)
        return Script.attempt(script, stage, held, last)

    out = walk(stages, attempt, lambda x, i: x[i : i + 1], Script.nearly_met, StickyChoice())
    assert [c[0] for c in script.calls] == ["hard", "level:1", "level:0", "level:1", "fixed"]
    assert script.calls[3][1][0][0] == 0.3  # level 1 held at the violation it was found to need
    assert out.stage.name == "level:1" and out.x[1] == 0.5  # fixed failed: the last level's answer


def test_cascade_runs_the_skipped_hard_stage_when_the_levels_are_met():
    sticky, stages = StickyChoice(), plan("cascade", 2)
    script = Script({"hard": "infeasible", "level:1": [0.0, 0.5], "fixed": [0.0, 0.5]})
    script.run(stages, sticky)
    script.answers = {"hard": [0.0, 0.0], "level:1": [0.0, 1e-4]}
    out = script.run(stages, sticky)
    assert out.log == [("hard", "skipped"), ("level:1", "solved"), ("hard", "solved")] and out.stage.name == "hard"


def test_every_stage_failing_gives_no_answer_and_says_whether_time_was_the_cause():
    script = Script({"weighted": "infeasible", "relaxed": "time"})
    out = script.run(plan("weighted", 2), StickyChoice())
    assert out.x is None and out.out_of_time
    script = Script({"weighted": "infeasible", "relaxed": "error"})
    out = script.run(plan("weighted", 2), StickyChoice())
    assert out.x is None and not out.out_of_time


def test_budget_values_and_description():
    assert Budget().describe() == "work cap: the solver's own iterations per stage"
    assert Budget(iterations=50).describe() == "work cap: 50 iterations per stage"
    assert Budget.wall_clock(500).describe().startswith("wall clock: 500 µs per step")
    assert not Budget().deadline and Budget(seconds=ROBOT_DEADLINE).deadline
    for bad in ({"iterations": 0}, {"iterations": 2.5}, {"iterations": True}, {"seconds": 0.0},
                {"seconds": float("nan")}, {"seconds": float("inf")}, {"seconds": -1e-3}):
        with pytest.raises(InvalidInputError, match="budget"):
            Budget(**bad)
    for bad in (0, -5, float("nan"), float("inf")):
        with pytest.raises(InvalidInputError, match="--time-budget-us"):
            Budget.wall_clock(bad, "--time-budget-us")
    with pytest.raises(InvalidInputError, match="budget"):
        QPSettings(budget=1e-3)
    with pytest.raises(InvalidInputError, match="time_budget"):
        make_backend("qp", solver="daqp", robot=RobotModel.panda(), time_budget=1e-3)


@pytest.mark.parametrize("name", ["level_l1", "level_l2", "relaxed_l2", "cascade_reg", "brake_acc", "dt"])
def test_an_infinite_qp_setting_is_refused(name):
    """An infinite weight passed (level_l2 = inf ended every step in the fallback, silently)."""
    with pytest.raises(InvalidInputError, match=f"{name} must be .*finite, got inf"):
        QPSettings(**{name: float("inf")})


@pytest.mark.parametrize("solver", ["daqp", "compiled:daqp"])
@pytest.mark.parametrize("feas_tol", [-1e-6, 0.0, float("nan"), float("inf")])
def test_a_feasibility_tolerance_that_accepts_nothing_is_refused(feas_tol, solver):
    """feas_tol ≤ 0 or NaN accepted no answer: every step ended in the fallback, silently."""
    with pytest.raises(InvalidInputError, match="QP backend: feas_tol must be positive and finite"):
        make_backend("qp", solver=solver, feas_tol=feas_tol)


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.panda()


def _far_tip(robot, backend) -> Controller:
    """The ready pose with the trocar half-way along the shaft and the tip target 20 m away: the
    all-hard QP is infeasible."""
    from rcmqp.model.robot import PANDA_READY_Q
    from rcmqp.model.terms import ModelTerms

    terms = ModelTerms(robot)
    terms.require("tool_ref")
    terms.require("tool_tip")
    terms.update(PANDA_READY_Q, np.zeros(robot.n), 0.0)
    ref, tip = (terms.frame(robot.frame_id(f)).position for f in ("tool_ref", "tool_tip"))
    stack = TaskStack([RCM(FixedPoint(0.5 * (ref + tip))), TipTracking(FixedPoint(tip + [20.0, 0, 0])),
                       NullSpaceImpedance()])
    ctrl = Controller(robot, stack, backend)
    ctrl.reset(PANDA_READY_Q)
    return ctrl


@pytest.mark.parametrize("cap", [2, 12, 630])
def test_a_work_cap_bounds_proxsuites_total_iterations(robot, cap):
    """proxsuite's outer and inner caps multiply: the work cap bounds what it counts in total (on an
    infeasible all-hard stage small caps are reached; the default 630 is not exceeded)."""
    from rcmqp.model.robot import PANDA_READY_Q

    be = make_backend("qp", solver="proxsuite", robot=robot, budget=Budget(iterations=cap), hard_first=True,
                      sticky=False, rate_from_zero=False)
    seen = []
    solve = be._solve_qp

    def counting(form, allowance):
        out = solve(form, allowance)
        seen.append((form.stage, be.iterations, out[1]))
        return out

    be._solve_qp = counting
    tau = _far_tip(robot, be).step(PANDA_READY_Q, np.zeros(robot.n), 0.0)
    assert seen[0][0] == "hard" and seen[0][2] in ("iterations", "infeasible")
    assert all(iterations <= cap for _, iterations, _ in seen)
    if cap <= 12:
        assert any(iterations == cap for _, iterations, _ in seen)  # the cap really bound
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= robot.limits.tau_max + 1e-12)


@pytest.mark.parametrize("solver", ["daqp", "casadi:daqp", "casadi:osqp", "casadi:highs", "clarabel", "osqp"])
def test_a_work_cap_of_one_iteration_ends_in_the_fallback(robot, solver):
    """One iteration per stage cannot solve the far-tip step: every stage fails (not for time) and the
    step is "fallback:solver", finite and inside the torque box."""
    from rcmqp.model.robot import PANDA_READY_Q

    be = make_backend("qp", solver=solver, robot=robot, budget=Budget(iterations=1), rate_from_zero=False)
    assert be.budget.describe() == "work cap: 1 iterations per stage"
    tau = _far_tip(robot, be).step(PANDA_READY_Q, np.zeros(robot.n), 0.0)
    assert be.status == "fallback:solver" and not be.outcome.out_of_time
    box = be.form.step_limits
    assert np.all(np.isfinite(tau)) and np.all(tau >= box.tau_lo) and np.all(tau <= box.tau_hi)
