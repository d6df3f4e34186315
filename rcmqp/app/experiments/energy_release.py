"""``rcmqp run energy-release``: a damped tip level lets the lightly damped compliance release, into the arm, energy
the levels loaded into its spring; plain and with an energy tank (docs/energy.md)."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, REALISM_OPTIONS, Experiment, Outcome, Setup
from rcmqp.app.experiments.common import Realism
from rcmqp.app.experiments.energy_tank import plain_and_tank
from rcmqp.app.scenarios import SpiralScenario


def release_scenario(base: SpiralScenario) -> SpiralScenario:
    """``base`` with the trocar 44 mm from the tip moving ±40 mm along z at 0.2 Hz (to 4 mm from the tip, where the
    tip level is ill-conditioned and damped), a 3 mm, one-turn spiral and the compliance's ζ = 0.2."""
    return replace(base, alpha=0.075, trocar_amplitude=0.04, trocar_frequency=0.2, turns=1.0, radius=0.003,
                   pitch=0.002, zeta_null=0.2)


def run(setup: Setup) -> Outcome:
    """Both runs on the ideal arm: with the one-period delay the 44 mm insertion loses the RCM within 0.3 s, and
    joint friction keeps the levels from loading the spring (docs/energy.md)."""
    return plain_and_tank(replace(setup, realism=Realism.ideal()), release_scenario(setup.base),
                          "a damped tip level: the null-space compliance plain and with an energy tank")


EXPERIMENT = Experiment("energy-release", "damped tip level, plain compliance vs energy tank", run,
                        refuses=(*PLATFORM_OPTIONS, "alpha", "trocar_amplitude", "trocar_frequency", "turns",
                                 *REALISM_OPTIONS, "push_force"))  # the ideal arm, its own spiral
