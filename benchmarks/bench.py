"""``python benchmarks/bench.py --out DIR [--quick]``: the same as ``rcmqp bench`` (:mod:`rcmqp.bench.suite`)."""

from __future__ import annotations

import sys

from rcmqp.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
