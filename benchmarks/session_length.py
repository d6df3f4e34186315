"""Report time and peak memory of unpaced dry runs by length: ``python benchmarks/session_length.py``.

Runs ``rcmqp robot --dry-run --no-pace --backend compiled --duration D`` in a subprocess per D and
prints the whole command's time, the loop's (``wall_time_s`` of metrics.json) and per step, the
end-of-run time per step (from the start line the command prints before its loop to its exit,
minus the loop), the peak RSS of the child and of its log writer.
``--paced D``: instead, paced dry runs of D s with the log streamed (``--out``) and without an output
directory, alternated ``--repeat`` times, and their step period's p99 and max.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CODE = ("import resource, sys; from rcmqp.cli.main import main; rc = main(sys.argv[1:]); "
        "print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)")
PERIOD = re.compile(r"step period \[µs\]: median ([\d.]+), p99 ([\d.]+), max ([\d.]+); "
                    r"jitter \|period − median\| p99 ([\d.]+), max ([\d.]+)")


def run(duration: float, root: str | None, paced: bool = False, out: bool = True) -> dict:
    """One dry run of ``duration`` [s]: whole [s], loop [s], steps, peak RSS [MB], period figures [µs]."""
    env = dict(os.environ)
    if root is not None:
        env["PYTHONPATH"] = root
    with tempfile.TemporaryDirectory() as folder:
        options = ([] if paced else ["--no-pace"]) + (["--out", folder] if out else [])
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-c", CODE, "robot", "--dry-run", "--backend", "compiled",
                                  "--duration", str(duration), "--no-progress", *options], env=env, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 cwd=folder)  # not the caller's folder: its rcmqp would come first on sys.path
        first = child.stdout.readline()  # "rcmqp robot: ...", printed just before the loop
        started = time.perf_counter()
        stdout, stderr = child.communicate()
        end = time.perf_counter()
        if child.returncode != 0:
            raise RuntimeError(f"dry run of {duration} s failed ({child.returncode}): {stderr[-2000:]}")
        rss = next(int(line.split()[1]) for line in stderr.splitlines() if line.startswith("maxrss_kb"))
        metrics = json.loads((Path(folder) / "metrics.json").read_text()) if out else {}
    period = [float(x) for x in PERIOD.search(first + stdout).groups()]
    return {"whole_s": end - start, "after_start_s": end - started, "loop_s": metrics.get("wall_time_s"),
            "steps": metrics.get("steps"), "rss_mb": rss / 1024, "period_us": period,
            "writer_mb": metrics.get("log_writer_peak_rss_mb")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("durations", nargs="*", type=float, default=[10.0, 60.0, 600.0])
    parser.add_argument("--root", default=None, help="PYTHONPATH of the rcmqp to time (default: the installed one)")
    parser.add_argument("--paced", type=float, default=None, help="compare paced runs of this length [s] instead")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    if args.paced is not None:
        print("| log | period median [µs] | p99 [µs] | max [µs] | jitter p99 [µs] | jitter max [µs] |")
        print("|---|---|---|---|---|---|")
        for _ in range(args.repeat):
            for out in (True, False):
                p = run(args.paced, args.root, paced=True, out=out)["period_us"]
                print(f"| {'streamed (--out)' if out else 'no --out'} | " + " | ".join(f"{x:.1f}" for x in p) + " |",
                      flush=True)
        return
    print("| session [s] | whole command [s] | loop [s] | loop [µs/step] | end of run [µs/step] | peak RSS [MB] | "
          "log writer's [MB] |")
    print("|---|---|---|---|---|---|---|")
    for duration in args.durations:
        r = run(duration, args.root)
        after = r["after_start_s"] - r["loop_s"]
        print(f"| {duration:g} | {r['whole_s']:.1f} | {r['loop_s']:.1f} | {r['loop_s'] / r['steps'] * 1e6:.1f} | "
              f"{after / r['steps'] * 1e6:.1f} | {r['rss_mb']:.0f} | "
              f"{'—' if r['writer_mb'] is None else round(r['writer_mb'])} |", flush=True)


if __name__ == "__main__":
    main()
