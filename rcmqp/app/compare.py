"""Side-by-side runs of several controllers on one scenario: JSON, markdown and overlay plots."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from rcmqp.app.experiments.common import notes_md
from rcmqp.app.plots import plot_overlay
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import metrics_table, run_and_write
from rcmqp.io import write_json
from rcmqp.solvers.registry import entry, make_backend


def compare(scenario: SpiralScenario, controllers: list[str], out: str | Path, progress: bool = True) -> dict:
    """Run each controller on ``scenario`` (same gains for all) and write ``comparison.json``, ``comparison.md``
    (with notes on warnings and stops) and ``comparison.png`` into ``out`` (plus each run's own folder)."""
    out = Path(out)
    results: dict[str, dict] = {}
    for name in controllers:
        run = replace(scenario, residual=entry(name).residual)
        results[name] = run_and_write(run, out / name, make_backend(name), progress, name=name)
    write_json(out / "comparison.json", results)
    (out / "comparison.md").write_text(metrics_table(results) + notes_md(results))
    logs = {name: dict(np.load(out / name / "log.npz")) for name in results}
    plot_overlay(logs, out / "comparison.png", f"spiral α={scenario.alpha}", torques=True)
    return results
