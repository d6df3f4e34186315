"""The user guide says what is true: its examples run, its figures are what the commands print
today, its API pages list every public name."""

from __future__ import annotations

import re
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


def _defining_module(package, name: str) -> str:
    """The module of ``package`` whose top level defines ``name`` (a class, function or constant)."""
    import ast
    import importlib
    import pkgutil

    obj = getattr(package, name)
    if hasattr(obj, "__module__") and hasattr(obj, "__qualname__"):
        return obj.__module__
    modules = [package.__name__] + [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    for module in modules:
        tree = ast.parse(Path(importlib.import_module(module).__file__).read_text())
        assigned = [node.targets if isinstance(node, ast.Assign) else [node.target]
                    for node in tree.body if isinstance(node, ast.Assign | ast.AnnAssign)]
        targets = [t.id for group in assigned for t in group if isinstance(t, ast.Name)]
        if name in targets:
            return module
    raise AssertionError(f"{package.__name__}.{name}: no module defines it")


def _has_docstring(module_name: str, name: str) -> bool:
    """The API pages render a member only with a docstring: a class's or function's own, or for a
    constant the string right after its assignment."""
    import ast
    import importlib
    import itertools

    module = importlib.import_module(module_name)
    obj = getattr(module, name)
    if hasattr(obj, "__qualname__"):
        return bool(obj.__dict__.get("__doc__") if isinstance(obj, type) else obj.__doc__)
    body = ast.parse(Path(module.__file__).read_text()).body
    for node, after in itertools.pairwise(body):
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return isinstance(after, ast.Expr) and isinstance(getattr(after.value, "value", None), str)
    return False


def test_api_reference_lists_every_public_name_of_solvers_tasks_and_limits():
    """Every name of the three packages' ``__all__`` is rendered by an API page: its defining module
    (or the name itself) is a ``::: ...`` entry of docs/reference/, and it has a docstring to render."""
    import re

    import rcmqp.limits
    import rcmqp.solvers
    import rcmqp.tasks

    pages = (EXAMPLES.parent / "reference").glob("*.md")
    rendered = {m for page in pages for m in re.findall(r"^::: ([\w.]+)", page.read_text(), re.M)}
    missing, undocumented = [], []
    for package in (rcmqp.solvers, rcmqp.tasks, rcmqp.limits):
        for name in package.__all__:
            module = _defining_module(package, name)
            if not {module, f"{module}.{name}", f"{package.__name__}.{name}"} & rendered:
                missing.append(f"{package.__name__}.{name} (defined in {module})")
            elif not _has_docstring(module, name):
                undocumented.append(f"{module}.{name}")
    assert not missing, f"not on any API page: {missing}"
    assert not undocumented, f"on an API page but without a docstring, so not rendered: {undocumented}"


ROOT = EXAMPLES.parents[1]
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _figures() -> dict:
    return runpy.run_path(str(ROOT / "docs" / "figures.py"))


def _differences(expected: str, actual: str) -> list[str]:
    """Where two texts differ: words exactly, numbers by more than one unit of their last printed digit."""
    words_e, words_a = NUMBER.split(expected), NUMBER.split(actual)
    numbers_e, numbers_a = NUMBER.findall(expected), NUMBER.findall(actual)
    if words_e != words_a or len(numbers_e) != len(numbers_a):
        return [f"the text differs:\n{expected}\n---\n{actual}"]
    out = []
    for e, a in zip(numbers_e, numbers_a, strict=True):
        mantissa, _, exponent = e.partition("e")
        digits = len(mantissa.partition(".")[2])
        if abs(float(e) - float(a)) > 1.0001 * 10.0 ** (int(exponent or 0) - digits):
            out.append(f"{e} is now {a}")
    return out


def test_fast_figures_are_what_their_commands_print_today(tmp_path):
    """The fast generated figures (a few seconds each) rerun and compared with the committed files:
    to one unit of the last printed digit (the runs are deterministic: the margin is for rounding
    on another CPU). The slow ones (Table I, tuning) are rerun only by ``python docs/figures.py``."""
    figures = _figures()
    fast = [name for name, f in figures["FIGURES"].items() if f.fast]
    assert len(fast) >= 4
    fresh = figures["generate"](fast, tmp_path)
    stale = {name: d for name, text in fresh.items()
             if (d := _differences((ROOT / "docs" / "generated" / f"{name}.md").read_text(), text))}
    assert not stale, f"regenerate with `python docs/figures.py --fast`: {stale}"


def test_every_figure_is_generated_and_shown_and_the_readme_carries_it_unchanged():
    """Each figure's file exists and is included by a page or the README, each include names a figure,
    and the README's generated blocks are the files' text (``python docs/figures.py`` writes both)."""
    figures = _figures()
    names = set(figures["FIGURES"])
    generated = {p.stem for p in (ROOT / "docs" / "generated").glob("*.md")}
    assert generated == names, f"generated files {sorted(generated)} vs figures {sorted(names)}"
    readme = (ROOT / "README.md").read_text()
    blocks = {m[2]: m[3] for m in figures["README_BLOCK"].finditer(readme)}
    pages = " ".join(p.read_text() for p in (ROOT / "docs").rglob("*.md"))
    included = set(re.findall(r'--8<-- "docs/generated/([\w-]+)\.md"', pages)) | set(blocks)
    assert included == names, f"included {sorted(included)} vs figures {sorted(names)}"
    changed = [name for name, text in blocks.items() if text != (ROOT / "docs/generated" / f"{name}.md").read_text()]
    assert not changed, f"README blocks edited by hand (run `python docs/figures.py {' '.join(changed)}`): {changed}"


def test_the_watching_pages_commands_parse_in_a_fresh_folder(tmp_path, monkeypatch):
    """Each ```bash block of docs/watching.md, its folders made by its own ``mkdir -p``: every ``rcmqp`` line parses
    (its --video folder exists, its options are the command's)."""
    import shlex

    import pytest

    from rcmqp.cli.main import build_parser

    monkeypatch.chdir(tmp_path)
    parser = build_parser()
    text = (EXAMPLES.parent / "watching.md").read_text()
    commands = 0
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            words = shlex.split(line.partition("#")[0])
            if words[:2] == ["mkdir", "-p"]:
                for folder in words[2:]:
                    (tmp_path / folder).mkdir(parents=True, exist_ok=True)
            elif "rcmqp" in words:
                try:
                    parser.parse_args(words[words.index("rcmqp") + 1:])
                except SystemExit:
                    pytest.fail(f"docs/watching.md: {line!r} does not parse in a fresh folder")
                commands += 1
    assert commands >= 5
