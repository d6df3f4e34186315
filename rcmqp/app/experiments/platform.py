"""``rcmqp run platform``: the three-arm platform (endoscope and two instruments), with and without the clearance."""

from __future__ import annotations

from dataclasses import fields, replace
from functools import partial

from rcmqp.app.experiments.base import REALISM_OPTIONS, Experiment, Outcome, Setup
from rcmqp.app.experiments.common import Failures, notes_md
from rcmqp.app.kept import written_on_stop
from rcmqp.app.platform import PlatformScenario, simulate_platform
from rcmqp.app.plots import plot_platform
from rcmqp.io import write_json
from rcmqp.runtime.log import RunLog
from rcmqp.sim.sensing import FR3_SENSING


def summary_table(runs: dict[str, dict], names: tuple[str, ...]) -> str:
    """Markdown: per run and arm, RCM residual max, simulated trocar-to-shaft max, tip error max
    [mm], torque peak [N m]; and the run's minimum shaft distance [mm]."""
    lines = ["| run | arm | RCM residual max [mm] | MuJoCo trocar-to-shaft max [mm] | tip error max [mm] | "
             "torque peak [N m] | min shaft distance [mm] |", "|" + "---|" * 7]
    for run, m in runs.items():
        for i, n in enumerate(names):
            dist = f"{m['shaft_distance_min_m'] * 1e3:.2f}" if i == 0 else ""
            rcm, sim = m[f"{n}/rcm_residual_max_abs_m"] * 1e3, m[f"{n}/sim_trocar_to_shaft_max_m"] * 1e3
            lines.append(f"| {run if i == 0 else ''} | {n} | {rcm:.4f} | {sim:.4f} | "
                         f"{m[f'{n}/tip_error_max_abs_m'] * 1e3:.3f} | {m[f'{n}/torque_peak_nm']:.2f} | {dist} |")
    return "\n".join(lines) + "\n"


def run(setup: Setup) -> Outcome:
    """``setup.options``: robots (3 catalog names), clearance, d_min [m], pan [m], compare, realism (bools). Per run
    (with the clearance, and with ``compare`` once more without it) a folder with log.npz, metrics.json and one plot
    per arm, also after a safety stop; summary.md / summary.json name the runs that stopped or failed."""
    o, out = setup.options, setup.out
    spiral = {f.name: getattr(setup.base, f.name) for f in fields(PlatformScenario) if hasattr(setup.base, f.name)}
    scenario = PlatformScenario(robots=o["robots"], clearance=o["clearance"], d_min=o["d_min"], pan=o["pan"],
                                mass_scale=1.1 if o["realism"] else 1.0, sensing=FR3_SENSING if o["realism"] else None,
                                **spiral)  # duration, gains, tissue, tool mass, dt
    platform = scenario.platform()
    chosen = setup.backend.build(platform)  # no wall-time budget: its fallback drops the clearance on a slow machine
    if scenario.clearance and not chosen.capabilities.inequality_rows:
        print(f"note: backend {chosen.name} takes no inequality rows: running without the clearance bound")
        scenario = replace(scenario, clearance=False)
    cases = {"with_clearance" if scenario.clearance else "without_clearance": scenario}
    if scenario.clearance and o["compare"]:
        cases["without_clearance"] = replace(scenario, clearance=False)
    demand = scenario.demand(platform, chosen.capabilities.limits)
    results: dict[str, dict] = {}
    failures = Failures()

    def write(case: str, arrays: dict, metrics: dict, sim) -> None:
        metrics["reference_demand"] = demand
        RunLog.save_arrays(arrays, out / case / "log.npz", sim.robot.joint_names)
        write_json(out / case / "metrics.json", metrics)
        plot_platform(arrays, out / case, {a.name: a.joints for a in sim.robot.arms}, cases[case].d_min,
                      title=f"{case} ({metrics['controller']})")

    for case, sc in cases.items():
        with failures.case(case):
            with written_on_stop(partial(write, case)):  # Ctrl-C or an error in the loop: what ran is written
                arrays, metrics, sim = simulate_platform(sc, setup.backend.build(platform), setup.progress)
            write(case, arrays, metrics, sim)
            results[case] = metrics
    (out / "summary.md").write_text(summary_table(results, scenario.names) + notes_md(results, failures))
    write_json(out / "summary.json", results | ({"failed_cases": dict(failures)} if failures else {}))
    failures.raise_any(out)
    report = ((out / "summary.md").read_text() + f"\nwrote {out / 'summary.md'}, summary.json and "
              f"per run log.npz, metrics.json, one plot per arm ({', '.join(results)})")
    return Outcome(results, report)


EXPERIMENT = Experiment("platform", "three arms: endoscope, left and right instrument", run,
                        refuses=("alpha", "trocar_amplitude", "trocar_frequency", "turns", "trocar_offset", "robot",
                                 "timing", "tank", "gains", "gain_schedule", "urdf", "mjcf", *REALISM_OPTIONS,
                                 "with_observer", "observer_gain", "push_force", "viewer", "video", "camera"),
                        uses_backend=True)
