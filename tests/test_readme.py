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
