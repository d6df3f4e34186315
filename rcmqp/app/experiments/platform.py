"""``rcmqp run platform``: the three-arm platform (endoscope and two instruments), with and without the clearance."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from rcmqp.app.experiments.base import Experiment, Outcome, Setup
from rcmqp.app.experiments.common import Failures, notes_md
from rcmqp.app.platform import PlatformScenario, simulate_platform
from rcmqp.app.plots import plot_platform
from rcmqp.exceptions import InvalidInputError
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


def run_platform(scenario: PlatformScenario, backend_factory, out: str | Path, progress: bool = True,
                 compare_without: bool = True) -> dict[str, dict]:
    """The scenario with ``backend_factory()`` (and, with ``compare_without`` and the clearance on, once more without
    the clearance bound); per run a folder with log.npz, metrics.json and one plot per arm, also after a safety stop;
    summary.md / summary.json over the runs, naming the runs that stopped or failed (then raises if one failed)."""
    out = Path(out)
    cases = {"with_clearance" if scenario.clearance else "without_clearance": scenario}
    if scenario.clearance and compare_without:
        cases["without_clearance"] = replace(scenario, clearance=False)
    demand = scenario.demand(scenario.platform(), backend_factory().capabilities.limits)
    results: dict[str, dict] = {}
    failures = Failures()
    for case, sc in cases.items():
        with failures.case(case):
            backend = backend_factory()
            if sc.clearance and not backend.capabilities.inequality_rows:
                raise InvalidInputError(f"backend {backend.name} takes no inequality rows (the clearance bound); "
                                        "use one that does, or run without the clearance")
            arrays, metrics, sim = simulate_platform(sc, backend, progress)
            metrics["reference_demand"] = demand
            RunLog.save_arrays(arrays, out / case / "log.npz", sim.robot.joint_names)
            write_json(out / case / "metrics.json", metrics)
            plot_platform(arrays, out / case, {a.name: a.joints for a in sim.robot.arms}, sc.d_min,
                          title=f"{case} ({metrics['controller']})")
            results[case] = metrics
    (out / "summary.md").write_text(summary_table(results, scenario.names) + notes_md(results, failures))
    write_json(out / "summary.json", results | ({"failed_cases": dict(failures)} if failures else {}))
    failures.raise_any(out)
    return results


def run(setup: Setup) -> Outcome:
    """``setup.options``: robots (3 catalog names), clearance, d_min [m], pan [m], compare, realism (bools)."""
    o, b = setup.options, setup.base
    scenario = PlatformScenario(
        robots=o["robots"], duration=b.duration, clearance=o["clearance"], d_min=o["d_min"], pan=o["pan"],
        kp_rcm=b.kp_rcm, kp_tip=b.kp_tip, kp_null=b.kp_null, tissue_stiffness=b.tissue_stiffness,
        tissue_damping=b.tissue_damping, tool_mass=b.tool_mass,
        mass_scale=1.1 if o["realism"] else 1.0, sensing=FR3_SENSING if o["realism"] else None,
    )
    platform = scenario.platform()

    def backend():
        # no wall-time budget: its fallback drops the clearance when the machine is slow
        return setup.backend.build(platform)

    chosen = backend()
    if scenario.clearance and not chosen.capabilities.inequality_rows:
        print(f"note: backend {chosen.name} takes no inequality rows: running without the clearance bound")
        scenario = replace(scenario, clearance=False)
    results = run_platform(scenario, backend, setup.out, setup.progress, compare_without=o["compare"])
    report = ((setup.out / "summary.md").read_text() + f"\nwrote {setup.out / 'summary.md'}, summary.json and "
              f"per run log.npz, metrics.json, one plot per arm ({', '.join(results)})")
    return Outcome(results, report)


EXPERIMENT = Experiment("platform", "three arms: endoscope, left and right instrument", run,
                        refuses=("alpha", "trocar_amplitude", "trocar_frequency"), uses_backend=True)
