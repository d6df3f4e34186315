"""``rcmqp tune SCENARIO --trials N --jobs J --out DIR``: Optuna gain tuning (see :mod:`rcmqp.app.tuning`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rcmqp.app.experiments import EXPERIMENTS
from rcmqp.app.tuning import SCENARIOS, TuneSettings, tune
from rcmqp.cli.options import add_robot_file_options, arm_from
from rcmqp.cli.types import MAX_DURATION, number, numbers, output_dir, text
from rcmqp.exceptions import InvalidInputError


def cmd_tune(args: argparse.Namespace) -> int:
    out = Path(args.out)
    alphas = args.alphas or ([args.alpha] if args.alpha is not None else list(EXPERIMENTS[args.scenario].tune_alphas))
    if len({f"{a:.2f}" for a in alphas}) != len(alphas):  # each names its study and folder alpha<α> by 2 decimals
        raise InvalidInputError(f"--alphas must list insertion factors distinct to two decimals, got {alphas}")
    storage = args.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    settings = TuneSettings(
        scenario=args.scenario, alpha=alphas[0], study=args.study or f"rcmqp-{args.scenario}", storage=storage,
        duration=args.duration, observer=not args.no_observer, seed=args.seed, trials=args.trials, jobs=args.jobs,
        heartbeat_interval=args.heartbeat_interval, grace_period=args.grace_period, arm=arm_from(args),
    )
    results = tune(settings, alphas, out, not args.no_progress)
    print(json.dumps({a: {k: r[k] for k in ("trial", "values", "ratio_to_reference", "reference_default_gains")}
                      for a, r in results.items()}, indent=1))
    written = "best_gains.json, trials.csv, pareto.png"
    print(f"wrote {out}/gain_schedule.json and, per α, {out}/alpha<α>/{written}" if len(alphas) > 1
          else f"wrote {out}/{written}")
    print(f"study {settings.study!r} in {storage} (optuna-dashboard {storage})")
    return 0


def add_tune_command(sub) -> None:
    """Register ``rcmqp tune`` on the CLI's subparsers."""
    p = sub.add_parser("tune", help="tune the gains with Optuna (Pareto front, best_gains.json, gain schedule)")
    p.add_argument("scenario", choices=SCENARIOS,
                   help="spiral (static trocar, α 0.5), insertion (α 0.25/0.5/0.75 with a schedule), moving-trocar")
    p.add_argument("--trials", type=number(1, 100_000, integer=True), default=40,
                   help="trials to finish per study, at most 100000 (default 40)")
    p.add_argument("--jobs", type=number(1, 256, integer=True), default=1,
                   help="local worker processes sharing the study (default 1)")
    p.add_argument("--out", type=output_dir, required=True,
                   help="output directory (also holds the default SQLite storage)")
    p.add_argument("--storage", type=text, default=None,
                   help="Optuna RDB URL, e.g. postgresql://user:pw@host/db (default sqlite in --out)")
    p.add_argument("--study", type=text, default=None,
                   help="study name (default rcmqp-SCENARIO; -alpha<α> added per depth)")
    alpha = p.add_mutually_exclusive_group()
    alpha.add_argument("--alpha", type=number(0, 1, True, True), default=None,
                       help="insertion factor of a single study")
    alpha.add_argument("--alphas", type=numbers(0, 1, True, True), default=None,
                       help="comma-separated insertion factors in (0, 1): one study each and a schedule")
    p.add_argument("--duration", type=number(0, MAX_DURATION, low_open=True), default=2.0,
                   help="trial duration [s] (default 2)")
    p.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=0,
                   help="sampler seed; reproduces a study with --jobs 1 (default 0)")
    p.add_argument("--no-observer", action="store_true", help="leave the momentum observer out of the search")
    p.add_argument("--heartbeat-interval", type=number(1, 3600, integer=True), default=5,
                   help="worker heartbeat [s] (default 5)")
    p.add_argument("--grace-period", type=number(2, 86400, integer=True), default=20,
                   help="a trial without heartbeat for this long [s] is failed and retried (default 20)")
    add_robot_file_options(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=cmd_tune)
