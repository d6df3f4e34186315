"""``rcmqp run insertion``: Table I cases a–c (static trocar at α = 0.75, 0.50, 0.25), or the one α given."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import Experiment, Outcome, Setup, case_report
from rcmqp.app.experiments.common import CASE_ALPHA, case_dir, run_cases, table_one, write_summary


def insertion_cases(alpha: float | None = None) -> dict[str, float]:
    """Run name → α: cases a–c, or the one α given (named by its Table I case if it is one)."""
    if alpha is None:
        return {case: CASE_ALPHA[case] for case in ("a", "b", "c")}
    named = [case for case in ("a", "b", "c") if CASE_ALPHA[case] == alpha]
    return {named[0] if named else f"alpha{alpha:.2f}": alpha}


def run(setup: Setup) -> Outcome:
    results, failures = run_cases(setup, [
        (case, case_dir(case, alpha), replace(setup.base, alpha=alpha, trocar_amplitude=0.0),
         {"observer_gain": setup.compensation}) for case, alpha in insertion_cases(setup.given.get("alpha")).items()])
    write_summary(setup.out, results, "insertion depth (cases a–c)", "\n" + table_one(results)[0], failures)
    return case_report(results, setup.out)


EXPERIMENT = Experiment("insertion", "static trocar, cases a–c", run, refuses=("trocar_amplitude", "trocar_frequency"),
                        tune_case="b", tune_alphas=(0.25, 0.5, 0.75))
