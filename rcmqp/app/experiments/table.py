"""``rcmqp table``: Table I cases a–d (and d without feed-forward) next to the paper's hardware values."""

from __future__ import annotations

from rcmqp.app.experiments.base import Experiment, Outcome, Setup
from rcmqp.app.experiments.common import CASE_ALPHA, case_dir, case_scenario, comparison_md, run_cases, table_one
from rcmqp.app.plots import plot_overlay
from rcmqp.io import write_json


def run(setup: Setup) -> Outcome:
    base, realism, out = setup.base, setup.realism, setup.out
    results, failures = run_cases(setup, [
        (case + suffix, case_dir(case, CASE_ALPHA[case], suffix), case_scenario(case, base, feed_forward=not suffix),
         {"observer_gain": setup.compensation}) for case, suffix in
        (("a", ""), ("b", ""), ("c", ""), ("d", ""), ("d", "_no_feedforward"))])
    table, data = table_one(results)
    data.update(realism=realism.describe(), duration_s=base.duration, observer_gain=setup.compensation,
                tissue={"stiffness_n_m": base.tissue_stiffness, "damping_n_s_m": base.tissue_damping},
                failed_cases=dict(failures))
    header = (f"# Table I — simulation (MuJoCo, realism {'on' if realism.active else 'off'}, "
              f"T = {base.duration} s) vs the paper's FR3 hardware\n\nUnits 1e-3 m, mean absolute value.\n\n")
    (out / "table.md").write_text(header + table + "\n" + comparison_md(results, "all metrics", failures))
    write_json(out / "table.json", data)
    plot_overlay({k: r.arrays for k, r in results.items()}, out / "comparison.png", "Table I cases")
    failures.raise_any(out)
    return Outcome({k: r.metrics for k, r in results.items()}, f"{table}\nwrote {out / 'table.md'} and table.json")

EXPERIMENT = Experiment("table", "the paper's cases a–d", run,
                        refuses=("alpha", "trocar_amplitude", "trocar_frequency", "push_force"))
