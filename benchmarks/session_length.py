"""Report time and peak memory of unpaced dry runs by length: ``python benchmarks/session_length.py``.

Runs ``rcmqp robot --dry-run --no-pace --backend compiled --duration D`` in a subprocess per D and
prints the whole command's time, the loop's (``wall_time_s`` of metrics.json), the end-of-run time per
step (whole − loop − a 1-step run's whole) and the peak RSS of the child.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run(duration: float, root: str | None) -> dict:
    """One dry run of ``duration`` [s]: whole [s], loop [s], peak RSS [MB]."""
    env = dict(os.environ)
    if root is not None:
        env["PYTHONPATH"] = root
    with tempfile.TemporaryDirectory() as out:
        code = ("import resource, sys; from rcmqp.cli.main import main; rc = main(sys.argv[1:]); "
                "print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); "
                "sys.exit(rc)")
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", code, "robot", "--dry-run", "--no-pace", "--backend", "compiled",
                               "--duration", str(duration), "--out", out, "--no-progress"],
                              env=env, capture_output=True, text=True)
        whole = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"dry run of {duration} s failed ({done.returncode}): {done.stderr[-2000:]}")
        rss = next(int(line.split()[1]) for line in done.stderr.splitlines() if line.startswith("maxrss_kb"))
        metrics = json.loads((Path(out) / "metrics.json").read_text())
    return {"whole_s": whole, "loop_s": metrics["wall_time_s"], "steps": metrics["steps"], "rss_mb": rss / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("durations", nargs="*", type=float, default=[10.0, 60.0, 600.0])
    parser.add_argument("--root", default=None, help="PYTHONPATH of the rcmqp to time (default: the installed one)")
    args = parser.parse_args()
    base = run(0.001, args.root)
    print(f"start-up (1-step run): {base['whole_s']:.2f} s, {base['rss_mb']:.0f} MB peak RSS")
    print("| session [s] | whole command [s] | loop [s] | end of run [µs/step] | peak RSS [MB] |")
    print("|---|---|---|---|---|")
    for duration in args.durations:
        r = run(duration, args.root)
        after = r["whole_s"] - r["loop_s"] - base["whole_s"]
        print(f"| {duration:g} | {r['whole_s']:.1f} | {r['loop_s']:.1f} | {after / r['steps'] * 1e6:.1f} | "
              f"{r['rss_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
