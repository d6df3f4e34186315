"""``rcmqp bench`` (the whole control step per backend) and ``rcmqp qp-export`` (the QPs as a qpbenchmark set)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from rcmqp.bench import QP_FAMILIES
from rcmqp.cli.types import names, number, output_dir
from rcmqp.io import write_json, write_text

BENCH_MAX_STEPS = 18000
"""Most replayed states per set of ``rcmqp bench``: the 20 s spiral from t = 2 s."""


def cmd_bench(args: argparse.Namespace) -> int:
    from rcmqp.bench.suite import BenchSettings, markdown, run_benchmarks

    settings = BenchSettings.quick() if args.quick else BenchSettings()
    given = {k: getattr(args, k) for k in ("steps", "passes", "arms") if getattr(args, k) is not None}
    result = run_benchmarks(replace(settings, **given, progress=not args.no_progress))
    out, text = Path(args.out), markdown(result)
    write_json(out / "bench.json", result)
    write_text(out / "bench.md", text)
    print(text)
    print(f"wrote {out / 'bench.json'} and {out / 'bench.md'} in {result['wall_time_s']:.0f} s")
    return 0


def add_bench_command(sub) -> None:
    p = sub.add_parser("bench", help="time the whole control step per backend as ratios to T0, the closed loop and "
                                     "scaling with arms (solver against solver: qp-export)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory for bench.json and bench.md")
    p.add_argument("--quick", action="store_true",
                   help="short run (~70 s on 2 cores): 800 states per set, 2 replays, scaling to 2 arms on 400 states")
    p.add_argument("--steps", type=number(100, BENCH_MAX_STEPS, integer=True), default=None,
                   help=f"replayed states per set, in [100, {BENCH_MAX_STEPS}] (default 4000; the 2 s sets have 2000)")
    p.add_argument("--passes", type=number(1, 10, integer=True), default=None,
                   help="replays of each backend, in [1, 10] (default 3)")
    p.add_argument("--arms", type=number(1, 4, integer=True), default=None,
                   help="scaling up to this many arms, in [1, 4] (default 3)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=cmd_bench)


def cmd_qp_export(args: argparse.Namespace) -> int:
    from rcmqp.bench.qp_export import MODULE, export

    for name, count in export(args.out, args.count, args.seed, tuple(args.families), not args.no_progress).items():
        print(f"{name}: {count} QPs")
    print(f"test set in {args.out}; run it with: python {Path(args.out) / (MODULE + '.py')} run")
    return 0


def add_qp_export_command(sub) -> None:
    p = sub.add_parser("qp-export", help="write the controller's QPs as a qpbenchmark test set")
    p.add_argument("--out", type=output_dir, required=True, help="folder of the test set")
    p.add_argument("--count", type=number(1, 1000, integer=True), default=25, help="QPs per family, in [1, 1000]")
    p.add_argument("--families", type=names(QP_FAMILIES), default=(),
                   help=f"comma-separated subset of {', '.join(QP_FAMILIES)} (default all)")
    p.add_argument("--seed", type=number(0, 2**31, integer=True), default=0, help="seed of the random states")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=cmd_qp_export)
