"""``rcmqp run moving-trocar``: case d with the trocar's ṗ_c, p̈_c feed-forward and without it."""

from __future__ import annotations

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import case_dir, case_scenario, run_cases, table_one


def run(setup: Setup) -> Outcome:
    """A given trocar amplitude [m] / frequency [Hz] replaces case d's (the runs are then named "moving")."""
    paper = case_scenario("d", setup.base)
    name = "moving" if any(getattr(paper, k) != v for k, v in setup.trocar_motion.items()) else "d"
    results, failures = run_cases(setup, [
        (f"{name}{suffix}", case_dir(name, paper.alpha, suffix),
         case_scenario("d", setup.base, not suffix, **setup.trocar_motion), {"observer_gain": setup.compensation})
        for suffix in ("", "_no_feedforward")])
    return write_summary(setup.out, results, "moving trocar (case d), with and without ṗ_c, p̈_c feed-forward",
                         table_one(results)[0], failures)


EXPERIMENT = Experiment("moving-trocar", "case d, α = 0.25", run, refuses=(*PLATFORM_OPTIONS, "alpha", "push_force"),
                        tune_case="d", tune_alphas=(0.25,))
