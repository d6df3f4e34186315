"""``rcmqp run energy-release``: a damped tip level lets the lightly damped compliance release, into the arm, energy
the levels loaded into its spring; plain and with an energy tank (docs/energy.md)."""

from __future__ import annotations

import json
from dataclasses import replace

from rcmqp.app.experiments.base import Experiment, Outcome, Setup
from rcmqp.app.experiments.common import Realism, run_cases, table_one, write_summary
from rcmqp.app.experiments.energy_tank import DEFAULT_TANK
from rcmqp.app.scenarios import SpiralScenario


def release_scenario(base: SpiralScenario) -> SpiralScenario:
    """``base`` with the trocar 44 mm from the tip moving ±40 mm along z at 0.2 Hz (to 4 mm from the tip, where the
    tip level is ill-conditioned and damped), a 3 mm, one-turn spiral and the compliance's ζ = 0.2."""
    return replace(base, alpha=0.075, trocar_amplitude=0.04, trocar_frequency=0.2, turns=1.0, radius=0.003,
                   pitch=0.002, zeta_null=0.2)


def run(setup: Setup) -> Outcome:
    """Both runs on the ideal arm: with the one-period delay the 44 mm insertion loses the RCM within 0.3 s, and
    joint friction keeps the levels from loading the spring (docs/energy.md)."""
    tank = setup.base.tank or DEFAULT_TANK
    results, failures = run_cases(replace(setup, realism=Realism.ideal()), [
        (key, key, replace(release_scenario(setup.base), tank=settings), {"observer_gain": setup.compensation})
        for key, settings in (("plain", None), ("tank", tank))])
    write_summary(setup.out, results, "a damped tip level: the null-space compliance plain and with an energy tank",
                  "\n" + table_one(results)[0], failures)
    summary = {key: {k: v for k, v in r.metrics["energy_j"].items() if k in ("nullspace", "tank")}
               for key, r in results.items()}
    return Outcome({k: r.metrics for k, r in results.items()},
                   json.dumps(summary, indent=1) + f"\nwrote {setup.out}/summary.md and one directory per run")


EXPERIMENT = Experiment("energy-release", "damped tip level, plain compliance vs energy tank", run,
                        refuses=("alpha", "trocar_amplitude", "trocar_frequency"))
