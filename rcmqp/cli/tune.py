"""``rcmqp tune SCENARIO --trials N --jobs J --out DIR``: Optuna gain tuning (see :mod:`rcmqp.app.tuning`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rcmqp.app.tuning import SCENARIOS, TuneSettings, default_alphas, tune
from rcmqp.exceptions import InvalidInputError


def _alphas(text: str) -> list[float]:
    try:
        values = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise InvalidInputError(f"--alphas must be comma-separated numbers in (0, 1), got {text!r}") from None
    if not values or len(set(values)) != len(values):
        raise InvalidInputError(f"--alphas must list distinct insertion factors, got {text!r}")
    return values


def cmd_tune(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.alphas is not None and args.alpha is not None:
        raise InvalidInputError("give either --alpha or --alphas, not both")
    if args.alphas is not None:
        alphas = _alphas(args.alphas)
    elif args.alpha is not None:
        alphas = [args.alpha]
    else:
        alphas = default_alphas(args.scenario)
    storage = args.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    settings = TuneSettings(
        scenario=args.scenario, alpha=alphas[0], study=args.study or f"rcmqp-{args.scenario}", storage=storage,
        duration=args.duration, observer=not args.no_observer, seed=args.seed, trials=args.trials, jobs=args.jobs,
        heartbeat_interval=args.heartbeat_interval, grace_period=args.grace_period,
    )
    out.mkdir(parents=True, exist_ok=True)
    results = tune(settings, alphas, out, not args.no_progress)
    print(json.dumps({a: {k: r[k] for k in ("trial", "values", "ratio_to_reference", "reference_default_gains")}
                      for a, r in results.items()}, indent=1))
    written = "best_gains.json, trials.csv, pareto.png"
    if len(alphas) > 1:
        print(f"wrote {out}/gain_schedule.json and, per α, {out}/alpha<α>/{written}")
    else:
        print(f"wrote {out}/{written}")
    print(f"study {settings.study!r} in {storage} (optuna-dashboard {storage})")
    return 0


def add_tune_command(sub) -> None:
    """Register ``rcmqp tune`` on the CLI's subparsers."""
    p = sub.add_parser("tune", help="tune the gains with Optuna (Pareto front, best_gains.json, gain schedule)")
    p.add_argument("scenario", choices=SCENARIOS,
                   help="spiral (static trocar, α 0.5), insertion (α 0.25/0.5/0.75 with a schedule), moving-trocar")
    p.add_argument("--trials", type=int, default=40, help="trials to finish per study (default 40)")
    p.add_argument("--jobs", type=int, default=1, help="local worker processes sharing the study (default 1)")
    p.add_argument("--out", required=True, help="output directory (also holds the default SQLite storage)")
    p.add_argument("--storage", default=None,
                   help="Optuna RDB URL, e.g. postgresql+psycopg2://user:pw@host/db (default sqlite in --out)")
    p.add_argument("--study", default=None, help="study name (default rcmqp-SCENARIO; -alpha<α> added per depth)")
    p.add_argument("--alpha", type=float, default=None, help="insertion factor of a single study")
    p.add_argument("--alphas", default=None, help="comma-separated insertion factors: one study each and a schedule")
    p.add_argument("--duration", type=float, default=2.0, help="trial duration [s] (default 2)")
    p.add_argument("--seed", type=int, default=0, help="sampler seed; reproduces a study with --jobs 1 (default 0)")
    p.add_argument("--no-observer", action="store_true", help="leave the momentum observer out of the search")
    p.add_argument("--heartbeat-interval", type=int, default=5, help="worker heartbeat [s] (default 5)")
    p.add_argument("--grace-period", type=int, default=20,
                   help="a trial without heartbeat for this long [s] is failed and retried (default 20)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=cmd_tune)
