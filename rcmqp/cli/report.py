"""``rcmqp report DIR``: metrics and plots again from a log on disk (also one cut off by a crash)."""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from rcmqp.exceptions import InvalidInputError

PLOT_POINTS = 100_000
"""At most this many steps are drawn (every k-th step of a longer log)."""


def add_report_command(sub) -> None:
    p = sub.add_parser("report", help="recompute metrics.json and plots from DIR/log.h5")
    p.add_argument("dir", help="the output directory of a run (holding log.h5)")
    p.add_argument("--out", default=None, help="where to write them (default DIR/report)")

    def run(args: argparse.Namespace) -> int:
        from rcmqp.app.plots import plot_run
        from rcmqp.io import prepare_out, write_json
        from rcmqp.runtime.logfile import CHUNK, iter_blocks, log_info, open_log, read_log
        from rcmqp.runtime.metrics import summarize

        path = Path(args.dir) / "log.h5"
        if not path.is_file():
            raise InvalidInputError(f"{args.dir}: no log.h5 there")
        try:
            with open_log(path) as file:
                meta, steps = log_info(file)[1], len(file["rows"])
        except OSError as err:  # e.g. cut off while it was being created
            raise InvalidInputError(f"{path} cannot be read as a log: {err}") from None
        if not steps:
            raise InvalidInputError(f"{path} holds no steps yet (the first chunk is written after {CHUNK} steps)")
        out = prepare_out(Path(args.out) if args.out is not None else Path(args.dir) / "report")
        limits = SimpleNamespace(**{k: np.asarray(v) for k, v in meta["limits"].items()})
        metrics = summarize(iter_blocks(path), meta["dt"], float("nan"), meta["backend"], meta.get("alpha", np.nan),
                             limits)
        every = max(1, -(-steps // PLOT_POINTS))
        arrays = read_log(path, every)
        write_json(out / "metrics.json", metrics)
        title = f"{meta.get('name', '')} ({meta['backend']})" + (f", every {every}th step" if every > 1 else "")
        plot_run(arrays, out, title=title.strip())
        print(f"{metrics['steps']} steps" + (f", stopped: {metrics['stop_reason']}" if metrics["stop_reason"] else "")
              + f"; wrote {out / 'metrics.json'} and plots")
        return 0

    p.set_defaults(func=run)
