"""``rcmqp run insertion``: Table I cases a–c (static trocar at α = 0.75, 0.50, 0.25), or the one α given."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import CASE_ALPHA, case_dir, run_cases, table_one


def run(setup: Setup) -> Outcome:
    """Cases a–c, or the one α given (named by its Table I case if it is one)."""
    alpha = setup.given.get("alpha")
    named = [case for case in "abc" if CASE_ALPHA[case] == alpha]
    cases = {c: CASE_ALPHA[c] for c in "abc"} if alpha is None else {named[0] if named else f"alpha{alpha:.2f}": alpha}
    results, failures = run_cases(setup, [
        (case, case_dir(case, a), replace(setup.base, alpha=a, trocar_amplitude=0.0),
         {"observer_gain": setup.compensation}) for case, a in cases.items()])
    return write_summary(setup.out, results, "insertion depth (cases a–c)", table_one(results)[0], failures)


EXPERIMENT = Experiment("insertion", "static trocar, cases a–c", run,
                        refuses=(*PLATFORM_OPTIONS, "trocar_amplitude", "trocar_frequency", "push_force"),
                        tune_case="b", tune_alphas=(0.25, 0.5, 0.75))
