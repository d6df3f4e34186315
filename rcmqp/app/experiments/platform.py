"""``rcmqp run platform``: the three-arm platform (endoscope and two instruments), with and without the clearance."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import Experiment, Outcome, Setup
from rcmqp.app.platform import PlatformScenario, run_platform
from rcmqp.sim.sensing import FR3_SENSING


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
