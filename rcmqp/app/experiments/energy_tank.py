"""``rcmqp run energy-tank``: case d's null-space compliance plain and with an energy tank (docs/energy.md)."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import case_scenario, run_cases, table_one
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.solvers.tank import TankSettings

DEFAULT_TANK = TankSettings(minimum=0.05, initial=0.1, maximum=1.0)
"""The tank of the "tank" run unless ``--tank`` gives one: 0.05 J to spend, less than the plain compliance injects."""


def plain_and_tank(setup: Setup, scenario: SpiralScenario, title: str) -> Outcome:
    """``scenario`` run with the plain compliance ("plain") and with the setup's tank or :data:`DEFAULT_TANK`."""
    tank = setup.base.tank or DEFAULT_TANK
    results, failures = run_cases(setup, [
        (key, key, replace(scenario, tank=settings), {"observer_gain": setup.compensation})
        for key, settings in (("plain", None), ("tank", tank))])
    energy = {key: {k: v for k, v in r.metrics["energy_j"].items() if k in ("nullspace", "tank")}
              for key, r in results.items()}
    return write_summary(setup.out, results, title, table_one(results)[0], failures, energy)


def run(setup: Setup) -> Outcome:
    return plain_and_tank(setup, case_scenario("d", setup.base, **setup.trocar_motion),
                          "case d: the null-space compliance plain and with an energy tank")


EXPERIMENT = Experiment("energy-tank", "case d, plain compliance vs energy tank", run,
                        refuses=(*PLATFORM_OPTIONS, "alpha", "push_force"))
