"""The robustness grid: the spiral off the ideal, one simulated cell per delay, observer mode, encoder noise,
mass error and case (modes and stability criterion in docs/experiments.md)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rcmqp.app.experiments import CASE_ALPHA, Realism, base_scenario, case_scenario, paper_speed_turns, simulate_case
from rcmqp.exceptions import InvalidInputError
from rcmqp.io import write_json
from rcmqp.runtime.safety import DEFAULT_RCM_THRESHOLD
from rcmqp.solvers.observer import DEFAULT_GAIN

DELAYS = (0, 1, 2)
"""Command delay [control periods]."""
OBSERVER_MODES = ("off", "on", "raw")
"""Observer modes of a cell (docs/experiments.md, the robustness grid)."""
OBSERVERS = ("off", "on")
"""The grid's default observer modes: no compensation on the state estimate, and compensation."""
NOISES = (0.0, 5e-7, 1e-5)
"""Encoder noise standard deviation [rad]."""
MASS_ERRORS = (-0.2, 0.0, 0.2)
"""Controller model mass error (links and tool) relative to the simulated arm."""
CASES = ("a", "d")
"""Table I cases: a (α = 0.75, static trocar) and d (α = 0.25, moving trocar)."""

CRITERION = (f"stable = the run reached its end without a safety stop: states and commands finite and the RCM "
             f"residual within the monitor threshold ({DEFAULT_RCM_THRESHOLD * 1e3:.0f} mm) at every step")

OBSERVER_DOC = {
    "on": f"momentum-observer compensation, K_O = {DEFAULT_GAIN:g} 1/s, P-law on the observer's state estimate",
    "off": "no compensation; P-law on the model-based state estimate predicted over the delay, "
           "correction gain from the encoder noise",
    "raw": "no compensation; P-law on the sensing's position and low-passed finite-difference velocity",
}
"""What each observer mode runs, as stored in ``robustness.json``."""


@dataclass(frozen=True)
class Cell:
    """One grid point (see the module constants for units)."""

    case: str
    delay_steps: int
    observer: str
    noise_std: float
    mass_error: float

    @property
    def name(self) -> str:
        mode = {"off": "noobs", "on": "obs", "raw": "raw"}[self.observer]
        return f"{self.case}_delay{self.delay_steps}_{mode}_noise{self.noise_std:g}_mass{self.mass_error:+.0%}"


def grid(cases: Sequence[str] = CASES, delays: Sequence[int] = DELAYS, observers: Sequence[str] = OBSERVERS,
         noises: Sequence[float] = NOISES, mass_errors: Sequence[float] = MASS_ERRORS) -> list[Cell]:
    """All combinations, in a fixed order."""
    checks = (("cases", cases, lambda c: c in CASE_ALPHA, "Table I cases a–d"),
              ("observers", observers, lambda o: o in OBSERVER_MODES, ", ".join(OBSERVER_MODES)),
              ("delays", delays, lambda d: int(d) == d and d >= 0, "non-negative integers [periods]"),
              ("noises", noises, lambda n: np.isfinite(n) and n >= 0, "non-negative numbers [rad]"),
              ("mass errors", mass_errors, lambda m: np.isfinite(m) and m > -1, "numbers > -1 (relative)"))
    for name, values, valid, what in checks:
        if not len(values) or not all(valid(v) for v in values):
            raise InvalidInputError(f"robustness {name} must be a non-empty list of {what}, got {list(values)}")
    return [Cell(c, int(d), o, float(n), float(m))
            for c, d, o, n, m in itertools.product(cases, delays, observers, noises, mass_errors)]


def run_cell(cell: Cell, duration: float, arm: dict | None = None) -> dict:
    """Simulate one cell for ``duration`` [s] (at the paper's path speed) on the arm of the :class:`SpiralScenario`
    fields ``arm`` (default the Panda); its JSON-ready result."""
    realism = Realism()
    realism = replace(realism, link_mass_scale=1.0 + cell.mass_error, tool_mass_scale=1.0 + cell.mass_error,
                      sensing=replace(realism.sensing, delay_steps=cell.delay_steps, noise_std=cell.noise_std))
    scenario = case_scenario(cell.case, base_scenario(duration, turns=paper_speed_turns(duration),
                                                      **(arm or {})))
    start = time.perf_counter()
    result = simulate_case(cell.name, scenario, realism, DEFAULT_GAIN if cell.observer == "on" else None,
                           progress=False, state_estimate=cell.observer == "off")
    m = result.metrics
    tau = result.arrays["tau"]
    rate = np.abs(np.diff(tau, axis=0)).max(axis=1) if len(tau) > 1 else np.zeros(0)
    limit = realism.sensing.torque_rate_limit * scenario.dt
    return {
        **asdict(cell), "name": cell.name, "stable": m["stop_reason"] is None, "stop_reason": m["stop_reason"],
        "stop_time_s": None if m["stop_step"] is None else m["stop_step"] * scenario.dt,
        **{k: m[k] for k in ("tip_error_mean_abs_m", "tip_error_max_abs_m", "rcm_residual_mean_abs_m",
                             "rcm_residual_max_abs_m", "torque_peak_nm", "state_estimate_gain")},
        "rate_limited_share": float(np.mean(rate >= limit * (1 - 1e-9))) if len(rate) else 0.0,
        "steps": m["steps"], "wall_time_s": time.perf_counter() - start,
    }


def run_grid(cells: Sequence[Cell], duration: float, out: str | Path, jobs: int | None = None,
             progress: bool = True, arm: dict | None = None) -> dict:
    """Run ``cells`` in ``jobs`` processes (default: all cores) on ``arm`` (see :func:`run_cell`); write
    robustness.json and robustness.png into ``out``; return the JSON-ready summary."""
    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise InvalidInputError(f"robustness --jobs must be at least 1, got {jobs}")
    arm_record = base_scenario(duration, **(arm or {})).arm()  # a bad duration refused here, not in every worker
    with ProcessPoolExecutor(max_workers=min(jobs, len(cells))) as pool:
        futures = [pool.submit(run_cell, cell, duration, arm) for cell in cells]
        for future in tqdm(as_completed(futures), total=len(futures), desc="robustness cells", unit="cell",
                           disable=not progress):
            future.result()  # a failed cell raises as soon as it ends
    results = [future.result() for future in futures]  # in the cells' order
    summary = {
        "criterion": CRITERION, "duration_s": duration, "arm": arm_record, "observer_gain": DEFAULT_GAIN,
        "observer_modes": OBSERVER_DOC,
        "realism": Realism().describe(), "stable_cells": sum(r["stable"] for r in results),
        "unstable_cells": [r["name"] for r in results if not r["stable"]], "cells": results,
    }
    write_json(Path(out) / "robustness.json", summary)
    plot_heatmap(results, Path(out) / "robustness.png", duration)
    return summary


def plot_heatmap(results: Sequence[dict], path: str | Path, duration: float) -> Path:
    """Mean RCM residual norm [mm] (log colour scale) per cell; rows case × observer × delay,
    columns noise × mass error; unstable cells grey, crossed and labelled with their stop time."""
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from rcmqp.app.plots import save

    row_keys = sorted({(r["case"], r["observer"], r["delay_steps"]) for r in results})
    col_keys = sorted({(r["noise_std"], r["mass_error"]) for r in results})
    values = np.full((len(row_keys), len(col_keys)), np.nan)
    cells = {}
    for r in results:
        i = row_keys.index((r["case"], r["observer"], r["delay_steps"]))
        j = col_keys.index((r["noise_std"], r["mass_error"]))
        if r["stable"]:  # an unstable cell's mean up to its stop is not comparable: grey
            values[i, j] = max(float(np.linalg.norm(r["rcm_residual_mean_abs_m"])) * 1e3, 1e-6)
        cells[i, j] = r
    fig, ax = plt.subplots(figsize=(1.1 * len(col_keys) + 3, 0.45 * len(row_keys) + 2))
    finite = values[np.isfinite(values)]
    low = max(finite.min(), 1e-6) if finite.size else 1e-6
    norm = LogNorm(vmin=low, vmax=max(finite.max() if finite.size else 1e-5, 1.01 * low))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="lightgrey")
    image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, norm=norm, aspect="auto")
    for (i, j), r in cells.items():
        if r["stable"]:
            ax.text(j, i, f"{values[i, j]:.2g}", ha="center", va="center", fontsize=7, color="w")
        else:
            ax.text(j, i, f"✕ {r['stop_time_s']:.1f}s", ha="center", va="center", fontsize=7, color="r", weight="bold")
    ax.set_xticks(range(len(col_keys)), [f"noise {n:g}\nmass {m:+.0%}" for n, m in col_keys], fontsize=7)
    ax.set_yticks(range(len(row_keys)), [f"{c} obs {o} delay {d}" for c, o, d in row_keys],
                  fontsize=7)
    ax.set_title(f"mean RCM residual [mm] over {duration:g} s; grey ✕ = safety stop (unstable) at the time shown",
                 fontsize=9)
    fig.colorbar(image, ax=ax, label="mean RCM residual [mm]")
    return save(fig, path, dpi=120)
