"""``rcmqp report DIR``: metrics and plots again from a log on disk (also one cut off by a crash)."""

from __future__ import annotations

import argparse
from functools import partial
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
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")

    def run(args: argparse.Namespace) -> int:
        from tqdm import tqdm

        from rcmqp.app.plots import plot_run
        from rcmqp.io import prepare_out, write_json
        from rcmqp.runtime.logfile import CHUNK, READ_BLOCK, arrays_of, iter_blocks, log_info, open_log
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
        bar = partial(tqdm, unit="block", disable=args.no_progress, mininterval=0.5)
        blocks = bar(iter_blocks(path, READ_BLOCK), "report metrics", -(-steps // READ_BLOCK))
        metrics = summarize(blocks, meta["dt"], float("nan"), meta["backend"], meta.get("alpha", np.nan), limits)
        every = max(1, -(-steps // PLOT_POINTS))
        with open_log(path) as file:  # every k-th row of the first ``steps``, a block of READ_BLOCK of them at a time
            rows, size = file["rows"], READ_BLOCK * every
            parts = [rows[s:min(s + size, steps):every] for s in bar(range(0, steps, size), "report plots")]
            arrays = arrays_of(np.concatenate(parts), *log_info(file))
        write_json(out / "metrics.json", metrics)
        title = f"{meta.get('name', '')} ({meta['backend']})" + (f", every {every}th step" if every > 1 else "")
        plot_run(arrays, out, title=title.strip())
        print(f"{metrics['steps']} steps" + (f", stopped: {metrics['stop_reason']}" if metrics["stop_reason"] else "")
              + f"; wrote {out / 'metrics.json'} and plots")
        return 0

    p.set_defaults(func=run)
