"""``rcmqp table``: Table I cases a–d (and d without feed-forward) next to the paper's hardware values."""

from __future__ import annotations

from rcmqp.app.experiments.base import Experiment, Outcome, Setup
from rcmqp.app.experiments.common import (
    CaseResult,
    Failures,
    case_dir,
    case_scenario,
    comparison_md,
    simulate_case,
    table_one,
    write_case,
)
from rcmqp.app.plots3d import plot_comparison
from rcmqp.io import write_json


def run(setup: Setup) -> Outcome:
    base, realism, out = setup.base, setup.realism, setup.out
    results: dict[str, CaseResult] = {}
    failures = Failures()
    for key, case, ff in (("a", "a", True), ("b", "b", True), ("c", "c", True), ("d", "d", True),
                          ("d_no_feedforward", "d", False)):
        with failures.case(key):
            scenario = case_scenario(case, base, feed_forward=ff)
            result = simulate_case(key, scenario, realism, setup.compensation, progress=setup.progress)
            write_case(result, out / case_dir(case, scenario.alpha, "" if ff else "_no_feedforward"))
            results[key] = result
    table, data = table_one(results)
    data.update(realism=realism.describe(), duration_s=base.duration, observer_gain=setup.compensation,
                tissue={"stiffness_n_m": base.tissue_stiffness, "damping_n_s_m": base.tissue_damping},
                failed_cases=dict(failures))
    header = (f"# Table I — simulation (MuJoCo, realism {'on' if realism.active else 'off'}, "
              f"T = {base.duration} s) vs the paper's FR3 hardware\n\nUnits 1e-3 m, mean absolute value.\n\n")
    (out / "table.md").write_text(header + table + "\n" + comparison_md(results, "all metrics", failures))
    write_json(out / "table.json", data)
    if results:
        plot_comparison({k: r.arrays for k, r in results.items()}, out / "comparison.png", "Table I cases")
    failures.raise_any(out)
    return Outcome({k: r.metrics for k, r in results.items()}, f"{table}\nwrote {out / 'table.md'} and table.json")

EXPERIMENT = Experiment("table", "the paper's cases a–d", run,
                        refuses=("alpha", "trocar_amplitude", "trocar_frequency"))
