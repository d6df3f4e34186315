"""``rcmqp run nullspace-push``: a push–pull on link 2 taken up by the null-space compliance (K_n,P = 5 N m/rad)."""

from __future__ import annotations

from dataclasses import replace

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import BodyPush, PushPull, run_cases

DEFAULT_FORCE = 6.0
"""Peak push [N]."""


def link2_push_pull(force: float = DEFAULT_FORCE, duration: float = 20.0) -> BodyPush:
    """``force`` [N] along x and y at the elbow (origin of link 3) over 15–85 % of a ``duration`` [s] run,
    3.5 cycles (0.25 Hz from 3 to 17 s of the paper's 20 s)."""
    s = duration / 20.0
    return BodyPush("panda_link2", PushPull((force, force, 0.0), 0.25 / s, 3.0 * s, 17.0 * s, 0.5 * s),
                    at_body="panda_link3")


def run(setup: Setup) -> Outcome:
    force = DEFAULT_FORCE if setup.push_force is None else setup.push_force
    scenario = replace(setup.base, kp_null=5.0)
    pushes = {"no_push": [], "push_pull": [link2_push_pull(force, scenario.duration)]}
    results, failures = run_cases(setup, [(k, k, scenario, {"disturbances": p}) for k, p in pushes.items()])
    extra = "| run | max joint excursion abs(q − q0) per joint [rad] |\n|---|---|\n" + "".join(
        f"| {k} | {' '.join(f'{v:.3f}' for v in r.metrics['joint_excursion_max_rad'] or ())} |\n"
        for k, r in results.items()
    )
    T = scenario.duration
    title = f"null-space push–pull on link 2 ({force} N, {0.15 * T:g}–{0.85 * T:g} s), K_n,P = 5 N m/rad"
    return write_summary(setup.out, results, title, extra, failures)


EXPERIMENT = Experiment("nullspace-push", "the spiral with a push–pull on link 2", run,
                        refuses=(*PLATFORM_OPTIONS, "with_observer", "observer_gain"))
