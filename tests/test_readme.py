"""The README's stack example runs as written and yields a finite command."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def test_readme_stack_example_runs():
    text = (Path(__file__).parent.parent / "README.md").read_text()
    block = re.search(r"## Declaring a stack\n\n```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(block, namespace)
    assert namespace["command"].shape == (7,)
    assert np.all(np.isfinite(namespace["command"]))


def test_readme_stack_example_commands_nothing_at_rest_on_target():
    """At rest at PANDA_READY_Q with the tip on the spiral's start and the trocar on the shaft, every
    task error and rate is zero, so τ − g is round-off (1e-12 N m seen). 1e-9 N m is far above that and
    far below what a wrong start gives: a tip 1 µm off commands about 0.03 N m (0.11 mm: 3.3 N m)."""
    text = (Path(__file__).parent.parent / "README.md").read_text()
    block = re.search(r"## Declaring a stack\n\n```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(block, namespace)
    assert np.abs(namespace["command"]).max() < 1e-9


def test_readme_examples_run_in_order():
    """Every python block of the README, run one after the other (the second builds on the first):
    a 3-level stack with a bound row on the compiled QP gives a finite command and a status."""
    text = (Path(__file__).parent.parent / "README.md").read_text()
    namespace: dict = {}
    for block in re.findall(r"```python\n(.*?)```", text, re.S):
        exec(block, namespace)
    assert namespace["command"].shape == (7,) and np.all(np.isfinite(namespace["command"]))
    # the first step after a reset, at rest on target: the command (~0) is inside the rate box from zero
    assert namespace["controller"].backend.status == "solved"
    assert np.abs(namespace["command"]).max() < 1e-6


def test_readme_layout_lists_every_module():
    """Each module of the package is named in the README's layout line of its folder."""
    root = Path(__file__).parent.parent
    lines = (root / "README.md").read_text().split("## Layout", 1)[1].splitlines()
    missing = []
    for path in sorted((root / "rcmqp").rglob("*.py")):
        if path.stem == "__init__" and path.parent != root / "rcmqp":
            continue
        folder = f"- `{path.parent.relative_to(root).as_posix()}/`:"
        line = next((x for x in lines if x.startswith(folder)), "")
        if f"`{path.stem}`" not in line:
            missing.append(path.relative_to(root).as_posix())
    assert not missing, f"modules missing from the README's layout: {missing}"
