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


def test_readme_examples_run_in_order():
    """Every python block of the README, run one after the other (the second builds on the first):
    a 3-level stack with a bound row on the compiled QP gives a finite command and a status."""
    text = (Path(__file__).parent.parent / "README.md").read_text()
    namespace: dict = {}
    for block in re.findall(r"```python\n(.*?)```", text, re.S):
        exec(block, namespace)
    assert namespace["command"].shape == (7,) and np.all(np.isfinite(namespace["command"]))
    # the first step after a reset: the command rate is bounded from a zero command, as on the robot
    assert namespace["controller"].backend.status.startswith(("solved", "relaxed:"))
