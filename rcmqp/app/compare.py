"""Side-by-side runs of several controllers on one scenario: JSON, markdown and overlay plots."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rcmqp.app.experiments.common import notes_md
from rcmqp.app.plots import norms, overlay, times
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import metrics_table, run_and_write
from rcmqp.io import write_json
from rcmqp.solvers.registry import entry, make_backend


def compare(scenario: SpiralScenario, controllers: list[str], out: str | Path, progress: bool = True) -> dict:
    """Run each controller on ``scenario`` (same gains for all) and write ``comparison.json``, ``comparison.md``
    (with notes on warnings and stops) and ``comparison.png`` into ``out`` (plus each run's own folder)."""
    out = Path(out)
    results: dict[str, dict] = {}
    logs: dict[str, dict] = {}
    for name in controllers:
        run = replace(scenario, residual=entry(name).residual)
        results[name] = run_and_write(run, out / name, make_backend(name), progress, name=name)
        if results[name]["steps"]:  # a run stopped before its first step has nothing to draw
            logs[name] = dict(np.load(out / name / "log.npz"))
    write_json(out / "comparison.json", results)
    (out / "comparison.md").write_text(metrics_table(results) + notes_md(results))
    if logs:
        plot_overlay(logs, out / "comparison.png", title=f"spiral α={scenario.alpha}")
    return results


def plot_overlay(logs: dict[str, dict], path: Path, title: str = "") -> Path:
    """Tip error norm, lateral RCM residual norm, torque norm and torque-rate norm of each run,
    overlaid on log axes (coinciding runs are named in the legend)."""
    fig, axs = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    rates = {}
    for name, log in logs.items():
        t = log["t"]
        rates[name] = np.linalg.norm(
            np.vstack([np.zeros((1, log["tau"].shape[1])), np.diff(log["tau"], axis=0) / np.diff(t).mean()]), axis=1)
    panels = [norms(logs, "tip_error", 1e3), norms(logs, "rcm_residual", 1e3), norms(logs, "tau"), rates]
    labels = ["|tip error| [mm]", "|RCM residual| [mm]", "|τ| w/o gravity [N m]", "|τ̇| [N m/s]"]
    for ax, series, label in zip(axs, panels, labels, strict=True):
        overlay(ax, times(logs), series, log_scale=True)
        ax.set_ylabel(label)
    axs[0].set_title(title)
    axs[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
