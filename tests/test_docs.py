"""The user guide's runnable examples do what the guide says."""

from __future__ import annotations

import runpy
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


def test_custom_task_example_holds_all_three_levels():
    """3 s spiral; without the third level the same run gives 8.0e-7 m (RCM) and 2.87e-5 m (tip)."""
    example = runpy.run_path(str(EXAMPLES / "custom_task.py"))
    result = example["main"](duration=3.0)
    assert result["rcm_residual_mean_abs_m"] < 2e-6  # level 1 untouched by the new task
    assert result["tip_error_mean_abs_m"] < 4e-5  # level 2 as without it
    assert abs(result["elbow_off_plane_start_m"] - 0.02) < 1e-9
    assert result["elbow_off_plane_late_mean_abs_m"] < 1e-3  # 2 cm off the plane at the start, then on it


def test_custom_task_example_compiles_to_the_same_torques():
    """The example's rows, written in ops, are traced by the compiled closed form."""
    import numpy as np

    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

    plane = runpy.run_path(str(EXAMPLES / "custom_task.py"))["FrameOnPlane"]
    scenario, robot = SpiralScenario(duration=3.0), RobotModel.panda()

    def stack():
        return TaskStack([RCM(scenario.trocar(robot), kp=1500.0), TipTracking(scenario.reference(robot), kp=1000.0),
                          plane("panda_link4", [0.0, 1.0, 0.0], 0.02), NullSpaceImpedance(kp=5.0)])

    numeric, compiled = Controller(robot, stack()), Controller(robot, stack(), CompiledClosedForm(jit=False))
    numeric.reset(scenario.q0)
    compiled.reset(scenario.q0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, dq = scenario.q0 + 0.1 * rng.standard_normal(7), 0.2 * rng.standard_normal(7)
        expected = numeric.step(q, dq, 0.5)
        np.testing.assert_allclose(compiled.step(q, dq, 0.5), expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_docstrings_have_no_accidental_markdown_reference_links():
    """The API pages render docstrings as Markdown: ``[a, b] [m]`` reads as a link to an anchor
    "m" and fails the strict guide build. Write ``a ≤ x ≤ b [m]`` (or put the unit first) instead."""
    import ast
    import re

    pattern = re.compile(r"\] ?\[[^\]\[]*\]")
    found = []
    for path in sorted((EXAMPLES.parents[1] / "rcmqp").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            text = node.value.value if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) else None
            if isinstance(text, str):
                found += [f"{path.name}: {m.group()}" for m in pattern.finditer(text)]
    assert not found, found
