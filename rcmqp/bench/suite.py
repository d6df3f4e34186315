"""``rcmqp bench``: what a QP benchmark does not measure (solver against solver: ``rcmqp qp-export``): the whole
control step per backend as ratios to T0, the closed loop, and scaling with arms (method: docs/benchmarks.md)."""

from __future__ import annotations

import gc
import os
import time
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from tqdm import tqdm

from rcmqp.app.platform import platform_stack
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.app.trajectory import FixedPoint, Spiral, TrapezoidalProfile
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.catalog import default_tool
from rcmqp.model.platform import ArmSpec, Platform, placement
from rcmqp.model.terms import ModelTerms
from rcmqp.provenance import run_info
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import frame_positions
from rcmqp.solvers import make_backend
from rcmqp.tasks import AxisAlignment, FramePosition, NullSpaceImpedance

TIGHT_SCALE, BIND_SCALE = 0.28, 0.18
"""Torque box as a share of the FR3's: the tightened spiral (a few steps bind); its states replayed, all binding."""

START_TIME = 2.0
"""First replayed state of the paper's spiral [s]."""

CASES = (
    ("spiral", "paper", "closed-form", {}),
    ("spiral", "paper", "closed-form-compiled", {"median": 2.4}),
    ("spiral", "paper", "qp-daqp", {}),
    ("spiral", "paper", "qp-compiled-daqp", {"median": 3.6}),
    ("spiral", "4 levels (elbow)", "closed-form-compiled", {}),
    ("spiral", "4 levels (elbow)", "qp-compiled-daqp", {}),
    ("spiral", "4 levels (roll)", "closed-form-compiled", {}),
    ("spiral", "4 levels (roll)", "qp-compiled-daqp", {}),
    ("tightened", "paper", "qp-daqp", {}),
    ("tightened", "paper", "qp-compiled-daqp", {}),
    ("all bind", "paper", "qp-daqp", {}),
    ("all bind", "paper", "qp-compiled-daqp", {"median": 5.0, "p99": 8.0}),
)
"""The replays: state set, stack, backend and its targets as ratios to T0; the first per (states, stack): reference."""

LOOP_TARGET = ("compiled closed form, spiral 20 s", 40.0)
"""The closed loop (controller, safety layer, log, MuJoCo) that must run at least this many times real time."""

SCALING_BACKENDS = ("closed-form", "closed-form-compiled", "qp-compiled-daqp")


@dataclass(frozen=True)
class BenchSettings:
    """Replayed states per set, replays of each (the per-state best of them filters noise), platforms of 1..arms
    arms and their replayed states."""

    steps: int = 4000
    passes: int = 3
    arms: int = 3
    scaling_steps: int = 2000
    progress: bool = True

    @classmethod
    def quick(cls) -> BenchSettings:
        return cls(steps=800, passes=2, arms=2, scaling_steps=400)


@dataclass
class States:
    """Replayed states: q [rad], dq [rad/s] of shape (N, n), t [s] of shape (N,)."""

    q: np.ndarray
    dq: np.ndarray
    t: np.ndarray

    @classmethod
    def of(cls, arrays: dict, first: int, count: int) -> States:
        sl = slice(first, first + count)
        return cls(arrays["q"][sl], arrays["dq"][sl], arrays["t"][sl])

    def __len__(self) -> int:
        return len(self.t)

    def tiled(self, arms: int) -> States:
        """The same states for ``arms`` identical arms side by side."""
        return States(np.tile(self.q, arms), np.tile(self.dq, arms), self.t)


@dataclass
class Replay:
    """One replay: step and T0 times [µs], commands τ − g [N m] and statuses per state."""

    step: np.ndarray
    t0: np.ndarray
    tau: np.ndarray
    status: list[str]


def time_steps(controller: Controller, states: States) -> Replay:
    """Replay ``states`` through ``controller.command``, each step after one timed ``pin.computeAllTerms`` (T0 next)."""
    model, count = controller.robot.model, len(states)
    data, clock, command, backend = model.createData(), time.perf_counter, controller.command, controller.backend
    times, tau, status = np.zeros((count, 2)), np.zeros((count, controller.robot.n)), []
    gc.collect()
    gc.disable()  # as timeit does: a collection pause is not the step's cost
    try:
        for k in range(count):
            q, dq = states.q[k], states.dq[k]
            a = clock()
            pin.computeAllTerms(model, data, q, dq)
            b = clock()
            tau[k] = command(q, dq, float(states.t[k]), check=False)
            times[k] = clock() - b, b - a
            status.append(backend.status)
    finally:
        gc.enable()
    return Replay(times[:, 0] * 1e6, times[:, 1] * 1e6, tau, status)


def alone_t0(model: pin.Model, states: States, passes: int = 3) -> np.ndarray:
    """T0 alone [µs]: ``pin.computeAllTerms`` on each of ``states``, ``passes`` times in a tight loop, own Data."""
    data, clock, times = model.createData(), time.perf_counter, np.zeros((passes, len(states)))
    gc.collect()
    gc.disable()
    try:
        for i in range(passes):
            for k in range(len(states)):
                a = clock()
                pin.computeAllTerms(model, data, states.q[k], states.dq[k])
                times[i, k] = clock() - a
    finally:
        gc.enable()
    return times.ravel() * 1e6


def summary(replays: list[Replay], t0: float, reference: Replay | None = None) -> dict:
    """Median and p99 of the first replay as ratios to ``t0`` [µs] (T0 alone); the p99 of the per-state best over the
    replays; the median over T0 next to the step; the largest |Δτ| to ``reference`` [N m] (docs/benchmarks.md)."""
    first = replays[0]
    t0_next = float(np.median(first.t0))
    best_step = np.min([r.step for r in replays], axis=0)
    return {
        "steps": len(first.step), "passes": len(replays), "T0_us": t0, "T0_next_us": t0_next,
        "median_us": float(np.median(first.step)), "p99_us": float(np.percentile(first.step, 99)),
        "median_over_T0": float(np.median(first.step)) / t0, "p99_over_T0": float(np.percentile(first.step, 99)) / t0,
        "best_p99_over_T0": float(np.percentile(best_step, 99)) / t0,
        "median_over_T0_next": float(np.median(first.step)) / t0_next,
        "T0_p99_over_median": float(np.percentile(first.t0, 99)) / t0_next,  # the machine's own noise
        "torque_spread_nm": max(float(np.abs(r.tau - first.tau).max()) for r in replays),
        "max_torque_diff_nm": None if reference is None else float(np.abs(first.tau - reference.tau).max()),
        "status_counts": dict(Counter(first.status)),
    }


def timed(robot, stack: TaskStack, name: str, scale: float | None, states: States, q0: np.ndarray, passes: int,
          ) -> list[Replay] | dict:
    """``passes`` replays of the controller of ``stack`` and backend ``name`` (robot's limits, torque times ``scale``),
    reset to ``q0`` before each; a failing backend gives ``{"error": ...}``."""
    try:
        controller = Controller(robot, stack, make_backend(name, robot=robot, torque_limit_scale=scale))
        replays = []
        for _ in range(passes):
            controller.reset(q0)
            replays.append(time_steps(controller, states))
    except Exception as err:  # a failing backend is recorded, not fatal
        return {"error": f"{type(err).__name__}: {err}"}
    return replays


def summaries(runs: list, t0: float) -> list[dict]:
    """:func:`summary` of each run (replays, or an error entry kept as it is) against ``t0`` [µs]; the first run's
    first replay is the others' reference."""
    reference = runs[0][0] if isinstance(runs[0], list) else None
    return [summary(r, t0, reference if r is not runs[0] else None) if isinstance(r, list) else r for r in runs]


def bracketed(model: pin.Model, sets: list[States], timed_runs) -> tuple[list, dict]:
    """``timed_runs()`` between two :func:`alone_t0` loops on ``sets``: its result, T0 [µs] before, after, overall."""
    before = np.concatenate([alone_t0(model, s) for s in sets])
    runs = timed_runs()
    after = np.concatenate([alone_t0(model, s) for s in sets])
    return runs, {"before_us": float(np.median(before)), "after_us": float(np.median(after)),
                  "us": float(np.median(np.concatenate([before, after])))}


def four_level_stack(robot, scenario: SpiralScenario, third: str = "elbow") -> TaskStack:
    """RCM; tip; ``third`` held where it starts: "elbow" (panda_link4's height) or "roll" (the shaft roll); posture."""
    if third not in ("elbow", "roll"):
        raise InvalidInputError(f"four-level stack: third must be 'elbow' or 'roll', got {third!r}")
    paper = scenario.stack(robot)
    terms = ModelTerms(robot)
    frame = "panda_link4" if third == "elbow" else robot.ref_frame
    fid = terms.require(frame)
    terms.update(scenario.q0, np.zeros(robot.n), 0.0)
    start = terms.frame(fid)
    if third == "elbow":
        level = FramePosition(frame, FixedPoint(start.position.copy()), kp=50.0, axes="z", name="elbow")
    else:
        level = AxisAlignment(start.rotation[:, 1].copy(), frame=frame, axis="x", kp=50.0, name="roll")
    return TaskStack([paper.levels[0], paper.levels[1], level, paper.posture])


STACKS = {"paper": lambda robot, s: s.stack(robot),
          "4 levels (elbow)": lambda robot, s: four_level_stack(robot, s, "elbow"),
          "4 levels (roll)": lambda robot, s: four_level_stack(robot, s, "roll")}

ARM_SPACING = 0.8
"""Distance between neighbouring arm bases along y [m] in the scaling platforms."""


def bench_platform(arms: int, tool_mass: float = 0.2) -> Platform:
    """``arms`` Pandas (FR3 limits, the default tool of ``tool_mass`` [kg]) named arm0, arm1, …, ARM_SPACING apart."""
    return Platform.build([ArmSpec(f"arm{i}", "panda", tool=default_tool("panda", tool_mass),
                                   base=placement((0.0, ARM_SPACING * i, 0.0))) for i in range(arms)])


def bench_stack(platform: Platform, scenario: SpiralScenario) -> TaskStack:
    """Each arm's RCM (trocar at the scenario's α) and its own tip spiral, in :func:`platform_stack`."""
    trocars, references = {}, {}
    for a in platform.arms:
        ref, tip = (p[0] for p in frame_positions(platform, platform.q0[None], [a.ref_frame, a.tip_frame]))
        trocars[a.name] = FixedPoint(tip + scenario.alpha * (ref - tip))
        references[a.name] = Spiral(tip, scenario.radius, scenario.pitch, scenario.turns,
                                    profile=TrapezoidalProfile(scenario.duration))
    return platform_stack(platform, trocars, references, scenario.kp_rcm, scenario.kp_tip,
                          NullSpaceImpedance(kp=scenario.kp_null))


def closed_loop(scenario: SpiralScenario, name: str, robot, scale: float | None = None) -> tuple[dict, dict]:
    """The simulated run of ``scenario`` with backend ``name``: its log arrays and wall time, real-time factor."""
    arrays, metrics = simulate(scenario, make_backend(name, robot=robot, torque_limit_scale=scale), progress=False)
    steps = len(arrays["t"])
    return arrays, {"backend": name, "steps": steps, "wall_time_s": metrics["wall_time_s"],
                    "realtime_factor": steps * scenario.dt / metrics["wall_time_s"],
                    "stop_reason": metrics.get("stop_reason")}


def machine() -> dict:
    """CPU model, cores, load at the start, package versions and platform."""
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               "?") if os.path.exists("/proc/cpuinfo") else "?"
    return {"cpu": cpu, "cores": os.cpu_count(), "load_average_at_start": list(os.getloadavg()),
            **run_info(solver="daqp", time_bound="work cap")}


def run_benchmarks(settings: BenchSettings) -> dict:
    """Everything in bench.json: the replays, the closed loops, scaling and the judged targets."""
    started = time.perf_counter()
    result: dict = {"machine": machine(), "settings": settings.__dict__}
    paper = SpiralScenario()
    tight = replace(paper, duration=2.0)
    robot = paper.robot()
    bar = tqdm(total=len(CASES) + 2 + settings.arms, desc="bench", disable=not settings.progress)
    arrays, spiral_loop = closed_loop(paper, "closed-form-compiled", robot)
    tight_arrays, tight_loop = closed_loop(tight, "qp-compiled-daqp", robot, TIGHT_SCALE)
    tight_states = States.of(tight_arrays, 0, settings.steps)
    sets = {"spiral": (paper, States.of(arrays, round(START_TIME / paper.dt), settings.steps), None),
            "tightened": (tight, tight_states, TIGHT_SCALE), "all bind": (tight, tight_states, BIND_SCALE)}
    result["states"] = {name: {"count": len(s), "t_from_s": float(s.t[0]), "t_to_s": float(s.t[-1]),
                               "torque_limit_scale": scale, "spiral_duration_s": sc.duration}
                        for name, (sc, s, scale) in sets.items()}

    def cases() -> dict:
        runs: dict = {}
        for states_name, stack, name, _ in CASES:
            bar.set_postfix_str(f"{states_name}: {name}")
            scenario, states, scale = sets[states_name]
            runs.setdefault((states_name, stack), []).append(
                timed(robot, STACKS[stack](robot, scenario), name, scale, states, scenario.q0, settings.passes))
            bar.update()
        return runs

    runs, result["T0"] = bracketed(robot.model, [sets["spiral"][1], tight_states], cases)
    entries = {key: iter(summaries(group, result["T0"]["us"])) for key, group in runs.items()}
    result["replays"] = [{"states": s, "stack": k, "backend": b} | next(entries[s, k]) | {"targets": targets}
                         for s, k, b, targets in CASES]
    loops = {LOOP_TARGET[0]: spiral_loop, "compiled QP, tightened spiral 2 s (torque x0.28)": tight_loop}
    for label, name in (("closed form, spiral 20 s", "closed-form"), ("compiled QP, spiral 20 s", "qp-compiled-daqp")):
        loops[label] = closed_loop(paper, name, robot)[1]
        bar.update()
    result["closed_loop"] = loops
    result["scaling"] = scaling(settings, paper, States.of(arrays, round(START_TIME / paper.dt),
                                                           settings.scaling_steps), bar)
    bar.close()
    result["targets"] = judged(result)
    result["wall_time_s"] = time.perf_counter() - started
    return result


def scaling(settings: BenchSettings, scenario: SpiralScenario, base: States, bar) -> list[dict]:
    """The closed forms and the compiled QP (FR3 limits) on platforms of 1..arms Pandas, as ratios to each platform's
    own T0 alone; torques compared with the numpy closed form's."""
    rows = []
    for arms in range(1, settings.arms + 1):
        robot, states = bench_platform(arms, scenario.tool_mass), base.tiled(arms)
        stack = bench_stack(robot, scenario)
        runs, t0 = bracketed(robot.model, [states], lambda r=robot, k=stack, s=states: [
            timed(r, k, name, None, s, r.q0, 1) for name in SCALING_BACKENDS])
        rows.append({"arms": arms, "joints": robot.n, "T0_us": t0["us"]}
                    | dict(zip(SCALING_BACKENDS, summaries(runs, t0["us"]), strict=True)))
        bar.update()
    return rows


def judged(result: dict) -> list[dict]:
    """Each target with its measured value (and, for a p99, the per-state best over the replays) and whether met."""
    out = []
    for row in (r for r in result["replays"] if "error" not in r):
        for stat, target in row["targets"].items():
            value = row[f"{stat}_over_T0"]
            entry = {"what": f"{row['states']}, {row['stack']}: {row['backend']} {stat}/T0", "value": value,
                     "target": target, "met": value <= target}
            if stat == "p99":
                entry |= {"best": row["best_p99_over_T0"], "best_met": row["best_p99_over_T0"] <= target}
            out.append(entry)
    label, target = LOOP_TARGET
    rtf = result["closed_loop"][label]["realtime_factor"]
    out.append({"what": f"closed loop, {label}: real-time factor", "value": rtf, "target": target,
                "larger": True, "met": rtf >= target})
    return out


def _f(x, digits: int = 2) -> str:
    if x is None:
        return "–"
    return f"{x:.1e}" if isinstance(x, float) and 0 < abs(x) < 1e-2 else f"{x:.{digits}f}"


def _t0(result: dict) -> str:
    t0 = result.get("T0")
    return "–" if t0 is None else (f"{t0['us']:.2f} µs (the median of a tight loop on the replayed states before "
                                   f"the replays, {t0['before_us']:.2f}, and after, {t0['after_us']:.2f})")


def markdown(result: dict) -> str:
    """bench.md: the machine, the replays and their targets, the closed loops, scaling; where solvers are compared."""
    m, s = result["machine"], result["states"]
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; Python {m['python']}, "
             f"pinocchio {m['packages'].get('pin')}, numpy {m['packages'].get('numpy')}; load average at start "
             f"{', '.join(f'{x:.1f}' for x in m['load_average_at_start'])}; {result['wall_time_s']:.0f} s.", "",
             f"States: *spiral* {s['spiral']['count']} of the paper's 20 s spiral from t = {START_TIME} s (limits "
             f"free); *tightened* {s['tightened']['count']} of the 2 s spiral with the torque box at {TIGHT_SCALE} of "
             f"the FR3's; *all bind* the same, box at {BIND_SCALE}. T0: `computeAllTerms` alone, {_t0(result)}; "
             "×T0 next: over the T0 timed right before each step. The columns: docs/benchmarks.md.", "",
             "| states | stack | backend | T0 [µs] | median [µs] | median ×T0 | p99 ×T0 | best p99 ×T0 | T0 p99/median "
             "| max \\|Δτ\\| | statuses | T0 next [µs] | median ×T0 next |", "|" + "---|" * 13]
    for r in result["replays"]:
        head = f"| {r['states']} | {r['stack']} | {r['backend']} |"
        if "error" in r:
            lines.append(f"{head} error: {r['error'][:100]} |" + " |" * 9)
            continue
        statuses = ", ".join(f"{k} {n}" for k, n in r["status_counts"].items())
        lines.append(f"{head} {_f(r['T0_us'])} | {_f(r['median_us'], 1)} | {_f(r['median_over_T0'])} | "
                     f"{_f(r['p99_over_T0'])} | {_f(r['best_p99_over_T0'])} | {_f(r['T0_p99_over_median'])} | "
                     f"{_f(r['max_torque_diff_nm'])} | {statuses} | {_f(r['T0_next_us'])} | "
                     f"{_f(r['median_over_T0_next'])} |")
    lines += ["", "Closed loop (controller, safety layer, log, MuJoCo; no tissue):", "",
              "| run | steps | wall [s] | real-time factor | stop |", "|---|---|---|---|---|"]
    for label, e in result["closed_loop"].items():
        lines.append(f"| {label} | {e['steps']} | {_f(e['wall_time_s'])} | {_f(e['realtime_factor'], 1)} | "
                     f"{e['stop_reason'] or '–'} |")
    lines += ["", "Scaling (Pandas in one platform model, RCM and tip each; ×T0 to that model's T0 alone, p99 in "
              "brackets):", "",
              "| arms | joints | T0 [µs] | " + " | ".join(f"{b} ×T0" for b in SCALING_BACKENDS) + " |",
              "|" + "---|" * (3 + len(SCALING_BACKENDS))]
    for row in result["scaling"]:
        cells = ["error" if "error" in row[b] else f"{_f(row[b]['median_over_T0'])} ({_f(row[b]['p99_over_T0'])})"
                 for b in SCALING_BACKENDS]
        lines.append(f"| {row['arms']} | {row['joints']} | {_f(row['T0_us'])} | " + " | ".join(cells) + " |")
    lines += ["", "Targets:", "", "| target | measured | limit | met |", "|---|---|---|---|"]
    for t in result["targets"]:
        best = f" (best {_f(t['best'])}: {'yes' if t['best_met'] else 'no'})" if "best" in t else ""
        lines.append(f"| {t['what']} | {_f(t['value'])} | {'≥' if t.get('larger') else '≤'} {t['target']} | "
                     f"{'yes' if t['met'] else 'no'}{best} |")
    lines += ["", "Solver against solver on the same QPs: `rcmqp qp-export --out DIR` writes them as a qpbenchmark "
              "test set (docs/benchmarks.md)."]
    return "\n".join(lines) + "\n"
