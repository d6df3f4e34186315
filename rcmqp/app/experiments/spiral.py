"""``rcmqp run spiral``: the paper's spiral once, on the chosen controller and backend."""

from __future__ import annotations

import json
from dataclasses import replace

from rcmqp.app.backend_choice import check_holds_gravity
from rcmqp.app.experiments.base import PLATFORM_OPTIONS, REALISM_OPTIONS, Experiment, Outcome, Setup
from rcmqp.app.session import run_and_write

HEADLINE = ("tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_peak_nm", "control_step_median_us",
            "max_torque_limit_violation_nm")


def run(setup: Setup) -> Outcome:
    robot = setup.base.robot()
    limits = setup.backend.limits(robot)
    if limits is not None:
        check_holds_gravity(robot, limits.tau_max, setup.base.q0,
                            f"--torque-limit-scale {setup.backend.torque_limit_scale}")
    scenario = replace(setup.base, residual=setup.backend.residual)
    metrics = run_and_write(scenario, setup.out, setup.backend.build(robot), setup.progress, name="spiral",
                            limits=limits, watch=setup.watch)
    video = f" and {setup.watch.video.path}" if setup.watch and setup.watch.video else ""
    warning = metrics["reference_demand"]["warning"]
    report = (json.dumps({k: metrics[k] for k in HEADLINE}, indent=1) + (f"\nwarning: {warning}" if warning else "")
              + f"\nwrote {setup.out / 'metrics.json'}, log.npz, table.md and plots{video}")
    return Outcome({"spiral": metrics}, report)


EXPERIMENT = Experiment("spiral", "the paper's spiral, one run", run,
                        refuses=(*PLATFORM_OPTIONS, *REALISM_OPTIONS, "with_observer", "observer_gain", "push_force"),
                        uses_backend=True, tune_case="b", tune_alphas=(0.5,))
