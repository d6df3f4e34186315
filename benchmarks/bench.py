"""Per-step controller benchmarks: ``python benchmarks/bench.py --out DIR [--quick]``.

The implementation lives in :mod:`rcmqp.bench.suite` (also ``rcmqp bench --out DIR``); see its docstring
for the method. Writes DIR/bench.json and DIR/bench.md.
"""

from __future__ import annotations

import sys

from rcmqp.bench.suite import main

if __name__ == "__main__":
    sys.exit(main())
