"""Regenerate the figures that the user guide and the README quote from rcmqp's commands.

``python docs/figures.py [NAME ...] [--fast]`` runs each figure's commands and writes
``docs/generated/<name>.md``. The guide's pages include those files (``--8<-- "docs/generated/…"``);
README.md carries the same text between ``<!-- generated: <name> -->`` and ``<!-- end generated -->``,
which this script rewrites too. Fast figures take seconds and tests/test_docs.py checks them against
a fresh run; slow ones (Table I, tuning, the robustness grid, the bench) are regenerated only here: all of them
took 17 min on a loaded 2-core machine, ``--fast`` 20 s. ``--list`` names them all; ``--work DIR``
keeps the runs and reuses them on the next call (to change a figure's text without rerunning).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomllib

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ROOT / "docs" / "generated"
README_BLOCK = re.compile(r"(<!-- generated: ([\w-]+) -->\n)(.*?)(<!-- end generated -->)", re.S)
CASES = ("a", "b", "c", "d", "d_no_feedforward")


class Runner:
    """Runs ``rcmqp`` commands once each in a work folder, which keeps their outputs and wall times [s]:
    a rerun on the same folder (``--work``) reuses what was run there."""

    def __init__(self, work: Path) -> None:
        self.work, self.wall = work, {}

    def __call__(self, *args: str) -> Path:
        """The output folder of ``rcmqp ARGS --out DIR``, run now or earlier in this work folder."""
        key = json.dumps(args)
        done = {json.loads(p.read_text())["args"]: p.parent for p in self.work.glob("run*/done.json")}
        if key not in done:
            out = self.work / f"run{len(list(self.work.glob('run*')))}"
            command = [sys.executable, "-m", "rcmqp", *args, "--no-progress", "--out", str(out)]
            start = time.perf_counter()
            ran = subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, env=_env())
            if ran.returncode not in (0, 3):  # 3: a run was stopped by the safety layer, which the figure shows
                raise subprocess.CalledProcessError(ran.returncode, command)
            record = {"args": key, "wall_time_s": time.perf_counter() - start, "machine": _machine()}
            (out / "done.json").write_text(json.dumps(record))
            done[key] = out
        self.wall[args] = json.loads((done[key] / "done.json").read_text())["wall_time_s"]
        return done[key]


@dataclass(frozen=True)
class Figure:
    """One generated file: ``make(run)`` returns its Markdown; ``fast`` if it takes seconds."""

    name: str
    fast: bool
    make: Callable[[Runner], str]


def _env() -> dict:
    """The environment of the commands: this repository's rcmqp first."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def metrics(folder: Path) -> dict:
    return json.loads((folder / "metrics.json").read_text())


def g3(value: float) -> str:
    """3 significant digits, no exponent."""
    return f"{float(f'{value:.3g}'):g}" if abs(value) >= 1e-4 else f"{value:.3g}"


def mm(values) -> str:
    return " / ".join(g3(v * 1e3) for v in values)


def command_line(*args: str) -> str:
    return "`rcmqp " + " ".join(args) + " --out DIR`"


def without_timing(text: str) -> str:
    """Markdown without the last column of its step-time table, which depends on the machine."""
    lines, cut = [], False
    for line in text.strip().splitlines():
        cut = line.startswith("|") and (cut or "step median" in line)
        lines.append(line.rsplit("|", 2)[0] + "|" if cut else line)
    return "\n".join(lines)


def quick_start(run: Runner) -> str:
    args = ("run", "spiral", "--alpha", "0.5")
    table = (run(*args) / "table.md").read_text()
    return (f"`table.md` of {command_line(*args)} (the step time, which depends on the machine, left out):\n\n"
            f"{without_timing(table)}\n")


def ideal_spiral(run: Runner) -> str:
    args = ("run", "spiral", "--tissue-stiffness", "0", "--tissue-damping", "0")
    m = metrics(run(*args))
    acc = max(m["task_acc_error_max"], m["constraint_acc_error_max"])
    um = [" / ".join(g3(v * 1e6) for v in m[key]) for key in ("tip_error_mean_abs_m", "rcm_residual_mean_abs_m")]
    return (f"On the 20 s spiral without tissue ({command_line(*args)}) the simulated task accelerations "
            f"equal the designed ones to {acc:.0e} at every step; mean absolute tip error {um[0]} µm "
            f"(x / y / z), mean RCM residual {um[1]} µm per axis.\n")


def smooth_timing(run: Runner) -> str:
    base = ("run", "spiral", "--tissue-stiffness", "0", "--tissue-damping", "0")
    runs = {"trapezoid": run(*base), "smooth": run(*base, "--timing", "smooth")}  # the default: ideal_spiral's run
    peaks = {t: metrics(out)["torque_rate_max_abs_nm_s"] for t, out in runs.items()}
    return (f"On the 20 s spiral without tissue its torque-rate peak is {g3(peaks['smooth'])} N m/s against "
            f"the trapezoid's {g3(peaks['trapezoid'])} N m/s, on the same path "
            f"({command_line(*base, '--timing', 'smooth')}, `metrics.json`'s `torque_rate_max_abs_nm_s`).\n")


def custom_task(run: Runner) -> str:
    example = ROOT / "docs" / "examples" / "custom_task.py"
    printed = subprocess.run([sys.executable, str(example)], cwd=ROOT, env=_env(), capture_output=True, text=True,
                             check=True).stdout
    return "```\n" + printed + "```\n"


def table_one(run: Runner) -> str:
    text = (run("table") / "table.md").read_text().split("\n", 2)[2]
    text = without_timing(text).replace("## all", "### All")
    return f"From {command_line('table')} (the step time left out):\n\n{text}\n"


def table_observer(run: Runner) -> str:
    args = ("table", "--with-observer")
    lines = (run(*args) / "table.md").read_text().split("## all metrics")[0].strip().splitlines()
    low = ("table", "--with-observer", "--observer-gain", "50")
    d = _cases(run(*low))["d"]["simulation"]["tip_error_mean_abs"]
    return (f"From {command_line(*args)}:\n\n" + "\n".join(line for line in lines if line.startswith("|"))
            + f"\n\nAt K_O = 50 1/s ({command_line(*low)}) case d's tip error is {' / '.join(g3(v) for v in d)} mm.\n")


def _config(folder: Path) -> dict:
    """The resolved options a command wrote to its folder."""
    return tomllib.loads((folder / "config.toml").read_text())


def _cases(folder: Path) -> dict:
    return json.loads((folder / "table.json").read_text())["cases"]


def table_brief(run: Runner) -> str:
    plain, observed = _cases(run("table")), _cases(run("table", "--with-observer"))
    rows = ["| case | tip x / y / z, default | with the observer | paper (FR3) | RCM x / y, default "
            "| with the observer | paper (FR3) |", "|---|---|---|---|---|---|---|"]
    for case in CASES[:4]:
        sources = (plain[case]["simulation"], observed[case]["simulation"], plain[case]["paper_fr3"])
        cells = [" / ".join(g3(v) for v in source[key])
                 for key in ("tip_error_mean_abs", "rcm_residual_mean_abs") for source in sources]
        rows.append(f"| {case} (α {plain[case]['alpha']:.2f}) | " + " | ".join(cells) + " |")
    return (f"Mean absolute errors [mm], 20 s runs, realism on: {command_line('table')} and "
            f"{command_line('table', '--with-observer')}.\n\n" + "\n".join(rows) + "\n")


ABLATION = {"all on (`rcmqp table`)": None,
            "without joint friction and armature (`--no-friction`)": ("--no-friction",),
            "mass mismatch only": ("--no-friction", "--no-noise", "--no-delay", "--no-rate-limit"),
            "sensing only (noise, delay, rate limit)": ("--no-friction", "--no-mismatch"),
            "none (`--ideal`)": ("--ideal",)}


def ablation(run: Runner) -> str:
    rows = ["| realism in `rcmqp run insertion` | case c tip error x / y / z [mm] |", "|---|---|"]
    for label, switches in ABLATION.items():
        if switches is None:
            tip = [v * 1e-3 for v in _cases(run("table"))["c"]["simulation"]["tip_error_mean_abs"]]
        else:
            summary = json.loads((run("run", "insertion", *switches) / "summary.json").read_text())
            tip = summary["c"]["tip_error_mean_abs_m"]
        rows.append(f"| {label} | {mm(tip)} |")
    return "\n".join(rows) + "\n"


def _case_metrics(folder: Path, case: str) -> dict:
    """metrics.json of one case of a ``rcmqp table`` folder (full precision; table.json is rounded)."""
    alpha = _cases(folder)[case]["alpha"]
    return metrics(folder / f"{case[0]}_alpha{alpha:.2f}{case[1:]}")


def table_ideal(run: Runner) -> str:
    folder = run("table", "--ideal")
    tips = ", ".join(f"{c} {g3(max(_case_metrics(folder, c)['tip_error_mean_abs_m']) * 1e6)}" for c in CASES[:4])
    rcm = max(max(_case_metrics(folder, c)["rcm_residual_mean_abs_m"]) for c in CASES[:4])
    stopped = _cases(folder)["d_no_feedforward"]
    stop = (f"the safety layer stops it at step {stopped['stop_step']}, {stopped['stop_step'] / 1000:.2f} s at 1 kHz "
            f"({stopped['stop_reason']})" if stopped["stop_reason"] else "it finishes")
    return (f"In the ideal simulation ({command_line('table', '--ideal')}) the largest mean tip error per axis "
            f"is, per case, {tips} µm, and the mean RCM residual at most {g3(rcm * 1e6)} µm; "
            f"d without feed-forward: {stop}.\n")


def flange_push(run: Runner) -> str:
    folder = run("run", "flange-push")
    runs = json.loads((folder / "summary.json").read_text())
    without, with_ = runs["without_observer"], runs["with_observer"]
    log = np.load(folder / "without_observer" / "log.npz")
    low = int(np.argmin(log["q"][:, 1]))
    return (f"`rcmqp run flange-push --out DIR` applies 8 N at the flange. Without the observer the mean tip "
            f"error is {mm(without['tip_error_mean_abs_m'])} mm, with a {g3(without['tip_error_max_abs_m'] * 1e3)} mm "
            f"peak; joint 2 reaches {log['q'][low, 1]:.2f} rad at t = {log['t'][low]:.2f} s. "
            f"With the observer (K_O = {g3(_config(folder)['observer_gain'])} 1/s) the mean tip error is "
            f"{mm(with_['tip_error_mean_abs_m'])} mm and the RCM residual {mm(with_['rcm_residual_mean_abs_m'])} mm "
            f"({mm(without['rcm_residual_mean_abs_m'])} mm without).\n")


PLATFORM = {"closed form, 20 s": ("run", "platform"),
            "closed form, 8 s, `--realism`": ("run", "platform", "--realism", "--duration", "8"),
            "QP with the clearance bound, 8 s": ("run", "platform", "--backend", "qp", "--solver", "proxsuite",
                                                 "--duration", "8", "--no-compare"),
            "the same, `--realism`": ("run", "platform", "--backend", "qp", "--solver", "proxsuite", "--duration", "8",
                                      "--no-compare", "--realism")}


def platform_runs(run: Runner) -> str:
    rows = ["| run | command | RCM: trocar-to-shaft max in MuJoCo [µm] | tip error max [mm] "
            "| shaft distance min [mm] | statuses (steps) |", "|---|---|---|---|---|---|"]
    for label, args in PLATFORM.items():
        summary = json.loads((run(*args) / "summary.json").read_text())
        m = summary.get("with_clearance") or summary["without_clearance"]
        arms = ("left", "right")
        rcm = " / ".join(g3(m[f"{a}/sim_trocar_to_shaft_max_m"] * 1e6) for a in arms)
        tip = " / ".join(g3(m[f"{a}/tip_error_max_abs_m"] * 1e3) for a in arms)
        kinds = {}
        for status, steps in m["status_counts"].items():
            kind = "relaxed, an RCM too" if status.startswith("relaxed:rcm") else status.split(":")[0]
            kinds[kind] = kinds.get(kind, 0) + steps
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
        rows.append(f"| {label} | `rcmqp {' '.join(args)} --out DIR` | {rcm} | {tip} "
                    f"| {m['shaft_distance_min_m'] * 1e3:.4f} | {statuses} |")
    return ("The two instruments (left / right); the endoscope holds its view. The shaft distance is the "
            "instruments' closest approach (the bound asks for at least 15 mm):\n\n" + "\n".join(rows) + "\n")


ROBUSTNESS = ("robustness", "--duration", "10", "--jobs", "1")


def robustness(run: Runner) -> str:
    """The grid's stable counts per case and observer mode and its unstable cells; also copies the
    heatmap to docs/images/robustness.png."""
    folder = run(*ROBUSTNESS)
    cells = json.loads((folder / "robustness.json").read_text())["cells"]
    shutil.copyfile(folder / "robustness.png", ROOT / "docs" / "images" / "robustness.png")
    groups = {}
    for c in cells:
        groups.setdefault((c["case"], c["observer"]), []).append(c["stable"])
    counts = ["| case | observer | stable cells |", "|---|---|---|"] + [
        f"| {case} | `{mode}` | {sum(s)} of {len(s)} |" for (case, mode), s in sorted(groups.items())]
    unstable = ["| case | observer | delay [periods] | encoder noise [rad] | mass error | stopped at [s] "
                "| torque peak [N m] | rate-limited steps |", "|---|---|---|---|---|---|---|---|"] + [
        f"| {c['case']} | `{c['observer']}` | {c['delay_steps']} | {c['noise_std']:g} | {c['mass_error']:+.0%} "
        f"| {c['stop_time_s']:.2f} | {g3(c['torque_peak_nm'])} | {c['rate_limited_share']:.0%} |"
        for c in cells if not c["stable"]]
    stable = sum(c["stable"] for c in cells)
    low = [c for c in cells if c["case"] == "d" and c["observer"] == "off" and c["noise_std"] <= 5e-7 and c["stable"]]
    tip = " / ".join(f"{g3(min(c['tip_error_mean_abs_m'][i] for c in low) * 1e3)}–"
                     f"{g3(max(c['tip_error_mean_abs_m'][i] for c in low) * 1e3)}" for i in range(3))
    rcm = " / ".join(g3(max(c["rcm_residual_mean_abs_m"][i] for c in low) * 1e3) for i in range(2))
    heavy = sorted((c for c in low if c["noise_std"] == 5e-7 and c["mass_error"] > 0 and c["delay_steps"] > 0),
                   key=lambda c: c["delay_steps"])
    shares = ", ".join(f"{c['rate_limited_share']:.0%} with {c['delay_steps']} period(s) of delay" for c in heavy)
    peaks = " / ".join(g3(c["torque_peak_nm"]) for c in heavy)
    return (f"{command_line(*ROBUSTNESS)}: **{stable} of {len(cells)} cells are stable.**\n\n" + "\n".join(counts)
            + ("\n\nThe unstable cells:\n\n" + "\n".join(unstable) if stable < len(cells) else "")
            + f"\n\nThe {len(low)} stable case-d `off` cells up to 5e-7 rad have a mean tip error of {tip} mm "
            f"(x / y / z, range over the cells) and a mean RCM residual of at most {rcm} mm. With +20 % mass and "
            f"5e-7 rad the command is rate-limited on {shares} (torque peaks {peaks} N m).\n")


def robustness_brief(run: Runner) -> str:
    cells = json.loads((run(*ROBUSTNESS) / "robustness.json").read_text())["cells"]
    unstable = {}
    for c in cells:
        if not c["stable"]:
            key = f"case {c['case']} `{c['observer']}` with {c['noise_std']:g} rad of noise"
            unstable[key] = unstable.get(key, 0) + 1
    where = "; ".join(f"{n} in {key}" for key, n in unstable.items()) or "none"
    return (f"{command_line(*ROBUSTNESS)} (cells: delay 0–2 periods, observer off / on, encoder noise 0 to "
            f"1e-5 rad, ±20 % mass error, cases a and d): {sum(c['stable'] for c in cells)} of {len(cells)} "
            f"cells stable. Unstable: {where}.\n")


TUNE_TRIALS = 40
TUNE = {"observer": ("tune", "insertion", "--trials", str(TUNE_TRIALS), "--jobs", "1"),
        "no observer": ("tune", "insertion", "--no-observer", "--trials", str(TUNE_TRIALS), "--jobs", "1")}


def _tuning_runs(run: Runner) -> dict[str, tuple[str, Path]]:
    """The four Table I settings of the tuning page: label -> (command args, folder)."""
    schedules = {k: str(run(*args) / "gain_schedule.json") for k, args in TUNE.items()}
    k_o = json.loads(Path(schedules["observer"]).read_text())["observer_gain"]
    settings = {"default": ("table",),
                f"default + observer ({g3(_config(run('table', '--with-observer'))['observer_gain'])} 1/s)":
                    ("table", "--with-observer"),
                "tuned schedule, no observer": ("table", "--gain-schedule", schedules["no observer"]),
                f"tuned schedule + observer ({g3(k_o)} 1/s)": ("table", "--gain-schedule", schedules["observer"])}
    return {label: (args, run(*args)) for label, args in settings.items()}


def tuning(run: Runner) -> str:
    runs = _tuning_runs(run)
    rows = ["| case | α | gains | tip e_x | tip e_y | tip e_z | RCM x_c,x | RCM x_c,y "
            "| torque rate mean [N m/s] | torque peak [N m] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for case in CASES:
        for label, (_, folder) in runs.items():
            sim, alpha = _cases(folder)[case]["simulation"], _cases(folder)[case]["alpha"]
            m = _case_metrics(folder, case)
            stop = " (stopped)" if m["stop_reason"] else ""
            rows.append(f"| {case} | {alpha:.2f} | {label}{stop} | " + " | ".join(
                f"{v:.4f}" for v in sim["tip_error_mean_abs"] + sim["rcm_residual_mean_abs"])
                + f" | {m['torque_rate_mean_abs_nm_s']:.1f} | {m['torque_peak_nm']:.2f} |")
        paper = _cases(folder)[case].get("paper_fr3")
        if paper:
            rows.append(f"| {case} | | paper (FR3 hardware) | " + " | ".join(
                f"{v:.4f}" for v in paper["tip_error_mean_abs"] + paper["rcm_residual_mean_abs"]) + " | | |")
    walls = "\n".join(f"| `rcmqp {' '.join(args)}` | {run.wall[args]:.0f} s | {_trial_time(run(*args))} "
                      f"| {_unstable(run(*args))} |" for args in TUNE.values())
    return (f"Each schedule from `rcmqp {' '.join(TUNE['observer'])}` (and the same with `--no-observer`), "
            "2 s trials at α = 0.25, 0.5 and 0.75, then `rcmqp table --gain-schedule FILE`. "
            "Errors in mm, mean absolute values, 20 s runs, realism on:\n\n" + "\n".join(rows)
            + f"\n\nWall times of the two studies on the machine that made this table "
            f"({json.loads((run(*TUNE['observer']) / 'done.json').read_text())['machine']}):\n\n"
            "| command | wall time | median trial | unstable trials of those finished, per α |\n"
            "|---|---|---|---|\n" + walls + "\n")


def _unstable(study: Path) -> str:
    """"α: unstable of finished" for each depth of a study folder (its trials.csv files)."""
    counts = []
    for folder in sorted(study.glob("alpha*")):
        states = [row["state"] for row in csv.DictReader((folder / "trials.csv").open())]
        counts.append(f"{folder.name[5:]}: {states.count('FAIL')} of {len(states)}")
    return ", ".join(counts)


def _trial_time(study: Path) -> str:
    """The median wall time [s] of a study's trials (all depths)."""
    times = [float(row["duration_s"]) for folder in study.glob("alpha*")
             for row in csv.DictReader((folder / "trials.csv").open())]
    return f"{statistics.median(times):.2f} s"


def tuning_brief(run: Runner) -> str:
    runs = list(_tuning_runs(run).items())
    shown = [runs[0], runs[2], runs[3]]
    rows = ["| case | " + " | ".join(label for label, _ in shown) + " |", "|---" * (len(shown) + 1) + "|"]
    for case in CASES[:4]:
        cells = [" / ".join(g3(v) for v in _cases(folder)[case]["simulation"]["tip_error_mean_abs"])
                 for _, (_, folder) in shown]
        rows.append(f"| {case} | " + " | ".join(cells) + " |")
    return ("Mean tip error x / y / z [mm], Table I (20 s, realism on) with `rcmqp table --gain-schedule FILE`, "
            f"the schedules from `rcmqp {' '.join(TUNE['observer'])}` (with and without `--no-observer`):\n\n"
            + "\n".join(rows) + "\n")


def bench(run: Runner) -> str:
    folder = run("bench")
    text = (folder / "bench.md").read_text().strip()
    return f"{command_line('bench')} ({run.wall[('bench',)]:.0f} s wall), its `bench.md`:\n\n{text}\n"


def bench_brief(run: Runner) -> str:
    text = (run("bench") / "bench.md").read_text()
    targets = text[text.index("| target |"):].split("\n\n")[0]
    return (f"{command_line('bench')}: one control step as a ratio to T0 = one pinocchio `computeAllTerms` timed "
            "alone in the same run (medians and p99 over thousands of replayed states; the full tables in "
            "docs/benchmarks.md):\n\n" + targets + "\n")


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} when it ended"


FIGURES = {f.name: f for f in (
    Figure("quick-start", True, quick_start),
    Figure("ideal-spiral", True, ideal_spiral),
    Figure("smooth-timing", True, smooth_timing),
    Figure("custom-task", True, custom_task),
    Figure("table-one", False, table_one),
    Figure("table-one-observer", False, table_observer),
    Figure("table-one-brief", False, table_brief),
    Figure("flange-push", False, flange_push),
    Figure("ablation", False, ablation),
    Figure("platform", False, platform_runs),
    Figure("robustness", False, robustness),
    Figure("robustness-brief", False, robustness_brief),
    Figure("table-one-ideal", False, table_ideal),
    Figure("tuning", False, tuning),
    Figure("tuning-brief", False, tuning_brief),
    Figure("bench", False, bench),
    Figure("bench-brief", False, bench_brief),
)}


def generate(names: list[str], work: Path) -> dict[str, str]:
    """The text of each named figure, from fresh runs in ``work``."""
    run = Runner(work)
    return {name: FIGURES[name].make(run) + _provenance(FIGURES[name]) for name in names}


def _provenance(figure: Figure) -> str:
    checked = "`tests/test_docs.py` reruns it and compares" if figure.fast else "slow: the tests do not rerun it"
    return f"\n*Written by `python docs/figures.py {figure.name}` ({checked}).*\n"


def readme_with(text: str, figures: dict[str, str]) -> str:
    """README text with its generated blocks replaced by the given figures (others kept)."""
    return README_BLOCK.sub(lambda m: m[1] + figures.get(m[2], m[3]) + m[4], text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="*", help="figures to regenerate (default: all)")
    parser.add_argument("--fast", action="store_true", help="only the fast figures")
    parser.add_argument("--list", action="store_true", help="list the figures and stop")
    parser.add_argument("--work", type=Path, help="keep the runs in this folder and reuse those it has")
    args = parser.parse_args()
    if args.list:
        for f in FIGURES.values():
            print(f"{f.name:20s} {'fast' if f.fast else 'slow'}")
        return
    names = args.names or [n for n, f in FIGURES.items() if f.fast or not args.fast]
    unknown = set(names) - set(FIGURES)
    if unknown:
        parser.error(f"unknown figures {sorted(unknown)}; known: {', '.join(FIGURES)}")
    if args.work:
        args.work.mkdir(parents=True, exist_ok=True)
        figures = generate(names, args.work)
    else:
        with tempfile.TemporaryDirectory() as work:
            figures = generate(names, Path(work))
    GENERATED.mkdir(exist_ok=True)
    for name, text in figures.items():
        (GENERATED / f"{name}.md").write_text(text)
        print(f"wrote docs/generated/{name}.md")
    readme = ROOT / "README.md"
    readme.write_text(readme_with(readme.read_text(), figures))


if __name__ == "__main__":
    main()
