"""``rcmqp run insertion | moving-trocar | flange-push | nullspace-push`` and ``rcmqp table``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from rcmqp.app.experiments import (
    Realism,
    mm_list,
    run_flange_push,
    run_insertion,
    run_moving_trocar,
    run_nullspace_push,
    run_table,
)
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import prepare_out
from rcmqp.cli.options import GIVEN_ONLY, scenario_from, tuned_observer_gain, watch_from
from rcmqp.cli.status import stop_exit_code
from rcmqp.exceptions import InvalidInputError
from rcmqp.sim.sensing import Sensing
from rcmqp.solvers.observer import DEFAULT_GAIN


def add_experiment_options(p: argparse.ArgumentParser) -> None:
    """Realism switches and experiment settings (ignored by ``run spiral``)."""
    g = p.add_argument_group("experiments (insertion, moving-trocar, flange-push, nullspace-push, table)")
    g.add_argument("--ideal", action="store_true", help="switch all realism off")
    g.add_argument("--no-friction", action="store_true", help="no joint friction / armature in the simulated arm")
    g.add_argument("--no-mismatch", action="store_true", help="controller model masses exact (default +10 %%)")
    g.add_argument("--no-noise", action="store_true", help="no encoder noise, true joint velocity")
    g.add_argument("--no-delay", action="store_true", help="no command delay (default one period)")
    g.add_argument("--no-rate-limit", action="store_true", help="no torque-rate limit (default 1000 N m/s)")
    g.add_argument("--seed", type=int, default=0, help="encoder-noise seed (default 0)")
    g.add_argument("--observer-gain", type=float, default=DEFAULT_GAIN,
                   help=f"momentum observer K_O [1/s] (flange-push, and --with-observer; default {DEFAULT_GAIN:g})")
    g.add_argument("--with-observer", action="store_true",
                   help="also compensate with the observer in insertion / moving-trocar / table")
    g.add_argument("--push-force", type=float, default=None,
                   help="peak push [N] (flange-push default 8, nullspace-push default 6)")


def realism_from(args: argparse.Namespace) -> Realism:
    if args.ideal:
        return Realism.ideal()
    realism = Realism()
    s = realism.sensing
    sensing = Sensing(
        noise_std=0.0 if args.no_noise else s.noise_std,
        velocity_cutoff_hz=None if args.no_noise else s.velocity_cutoff_hz,
        delay_steps=0 if args.no_delay else s.delay_steps,
        torque_rate_limit=None if args.no_rate_limit else s.torque_rate_limit,
        seed=args.seed,
    )
    return replace(
        realism, joints=None if args.no_friction else realism.joints, sensing=sensing,
        link_mass_scale=1.0 if args.no_mismatch else realism.link_mass_scale,
        tool_mass_scale=1.0 if args.no_mismatch else realism.tool_mass_scale,
    )


def _base_from(args: argparse.Namespace) -> SpiralScenario:
    return scenario_from(args)


def _observer_gain(args: argparse.Namespace) -> float | None:
    """A gain file's observer gain, else --observer-gain with --with-observer, else None."""
    tuned = tuned_observer_gain(args)
    if tuned is not None:
        return tuned
    return args.observer_gain if args.with_observer else None


def _refuse(args: argparse.Namespace, names: list[str], what: str) -> None:
    given = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is not None]
    if given:
        raise InvalidInputError(f"{what} does not take {', '.join(given)}")


def cmd_experiment(args: argparse.Namespace) -> int:
    """``rcmqp run NAME`` for the experiment names. Scenario options the user gave are used:
    ``--alpha`` runs only that insertion (insertion, flange-push, nullspace-push);
    ``--trocar-amplitude`` / ``--trocar-frequency`` replace the trocar motion (moving-trocar, and
    a moving trocar in the push experiments); options an experiment cannot use are refused."""
    base, realism = _base_from(args), realism_from(args)
    out = prepare_out(args.out)
    progress = not args.no_progress
    gain = _observer_gain(args)
    watch = watch_from(args)
    if args.scenario == "insertion":
        _refuse(args, ["trocar_amplitude", "trocar_frequency"], "rcmqp run insertion (static trocar, cases a–c)")
        results = run_insertion(base, realism, out, progress, gain, args.alpha, watch=watch)
    elif args.scenario == "moving-trocar":
        _refuse(args, ["alpha"], "rcmqp run moving-trocar (case d, α = 0.25)")
        results = run_moving_trocar(base, realism, out, progress, gain, args.trocar_amplitude, args.trocar_frequency,
                                    watch=watch)
    elif args.scenario == "flange-push":
        results = run_flange_push(base, realism, out, progress, args.observer_gain, args.push_force or 8.0, watch=watch)
    else:
        results = run_nullspace_push(base, realism, out, progress, args.push_force or 6.0, watch=watch)
    summary = {k: {"tip_error_mean_abs_mm": mm_list(r.metrics["tip_error_mean_abs_m"]),
                   "rcm_residual_mean_abs_mm": mm_list(r.metrics["rcm_residual_mean_abs_m"]),
                   "rcm_residual_max_abs_mm": round(r.metrics["rcm_residual_max_abs_m"] * 1e3, 4)}
               for k, r in results.items()}
    print(json.dumps(summary, indent=1))
    print(f"wrote {out}/summary.md, summary.json, comparison.png and one directory per run")
    return stop_exit_code({k: r.metrics for k, r in results.items()})


def cmd_table(args: argparse.Namespace) -> int:
    """``rcmqp table --out DIR``: the paper's cases, so α and the trocar motion are not options."""
    _refuse(args, list(GIVEN_ONLY), "rcmqp table (the paper's cases a–d)")
    base, realism = _base_from(args), realism_from(args)
    prepare_out(args.out)
    gain = _observer_gain(args)
    table, data = run_table(base, realism, args.out, not args.no_progress, gain)
    print(table)
    print(f"wrote {Path(args.out) / 'table.md'} and table.json")
    return stop_exit_code({k: {"stop_reason": c.get("stop_reason"), "stop_step": c.get("stop_step")}
                           for k, c in data["cases"].items()})


def add_table_command(sub, add_scenario_options: Callable[[argparse.ArgumentParser], None]) -> None:
    """Register ``rcmqp table`` on the CLI's subparsers."""
    table = sub.add_parser("table", help="run cases a–d with realism and write the paper's Table I")
    table.add_argument("--out", required=True, help="output directory")
    add_scenario_options(table)
    add_experiment_options(table)
    table.set_defaults(func=cmd_table)

