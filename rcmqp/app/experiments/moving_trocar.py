"""``rcmqp run moving-trocar``: case d with the trocar's ṗ_c, p̈_c feed-forward and without it."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import Experiment, Outcome, Setup, case_report
from rcmqp.app.experiments.common import (
    CASE_ALPHA,
    TROCAR_AMPLITUDE,
    TROCAR_FREQUENCY,
    case_dir,
    case_scenario,
    run_cases,
    table_one,
    write_summary,
)


def run(setup: Setup) -> Outcome:
    """A given trocar amplitude [m] / frequency [Hz] replaces case d's (the runs are then named "moving")."""
    amplitude = setup.given.get("trocar_amplitude", TROCAR_AMPLITUDE)
    frequency = setup.given.get("trocar_frequency", TROCAR_FREQUENCY)
    name = "d" if (amplitude, frequency) == (TROCAR_AMPLITUDE, TROCAR_FREQUENCY) else "moving"
    results, failures = run_cases(setup, [
        (f"{name}{suffix}", case_dir(name, CASE_ALPHA["d"], suffix),
         replace(case_scenario("d", setup.base, feed_forward=not suffix), trocar_amplitude=amplitude,
                 trocar_frequency=frequency), {"observer_gain": setup.compensation})
        for suffix in ("", "_no_feedforward")])
    write_summary(setup.out, results, "moving trocar (case d), with and without ṗ_c, p̈_c feed-forward",
                  "\n" + table_one(results)[0], failures)
    return case_report(results, setup.out)


EXPERIMENT = Experiment("moving-trocar", "case d, α = 0.25", run, refuses=("alpha",), tune_case="d",
                        tune_alphas=(0.25,))
