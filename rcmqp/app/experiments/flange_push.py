"""``rcmqp run flange-push``: a push at the flange, without and with the momentum observer's compensation."""

from __future__ import annotations

from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import BodyPush, Pulses, run_cases

DEFAULT_FORCE = 8.0
"""Peak push [N]."""


def flange_push(force: float = DEFAULT_FORCE, duration: float = 20.0) -> BodyPush:
    """A sin² bump of ``force`` [N] along +x over 25–40 % of a ``duration`` [s] run (5–8 s of the paper's
    20 s), then along −y over 55–70 %."""
    s = duration / 20.0
    pulses = ((5.0 * s, 3.0 * s, (force, 0.0, 0.0)), (11.0 * s, 3.0 * s, (0.0, -force, 0.0)))
    return BodyPush("panda_link8", Pulses(pulses))


def run(setup: Setup) -> Outcome:
    force = DEFAULT_FORCE if setup.push_force is None else setup.push_force
    T = setup.base.duration
    results, failures = run_cases(setup, [
        (key, key, setup.base, {"observer_gain": gain, "disturbances": [flange_push(force, T)]})
        for key, gain in (("without_observer", None), ("with_observer", setup.observer_gain))])
    return write_summary(setup.out, results,
                         f"flange push ({force} N peak at {0.25 * T:g}–{0.4 * T:g} s and {0.55 * T:g}–{0.7 * T:g} s), "
                         f"without / with observer K_O={setup.observer_gain} 1/s", failures=failures)


EXPERIMENT = Experiment("flange-push", "the spiral with a push at the flange", run,
                        refuses=(*PLATFORM_OPTIONS, "with_observer"))  # it runs without and with the observer
