"""Per-step controller benchmarks: step time split, QP backends, scaling, throughput.

Method: the spiral is simulated once with the closed form; its states (q, q̇, t) are then replayed
through each controller, so every backend is timed on exactly the same states. Each step is split
into model terms (:meth:`ModelTerms.update`), problem assembly (:meth:`TaskStack.evaluate`) and
solve (:meth:`Backend.solve`), timed with ``time.perf_counter``. T0 is the median time of
pinocchio's ``computeAllTerms`` alone on the same states, timed right before each step of the
same replay, so ratios to T0 cancel most of the machine's noise. Times are in µs.

Run ``python benchmarks/bench.py --out DIR`` or ``rcmqp bench --out DIR`` (``--quick`` for a
short run). Writes DIR/bench.json and DIR/bench.md.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
from tqdm import tqdm

from rcmqp.app.platform import platform_stack
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.app.trajectory import FixedPoint, Spiral, TrapezoidalProfile
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.io import write_json
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.catalog import default_tool
from rcmqp.model.platform import ArmSpec, Platform, placement
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.registry import backends, make_backend
from rcmqp.tasks import RCM, AxisAlignment, FramePosition, NullSpaceImpedance

TARGETS = {
    "closed_form_step_over_T0": 15.0,
    "compiled_closed_form_step_over_T0": 2.5,
    "compiled_qp_step_over_T0": 4.0,
    "qp_limits_step_over_T0": 7.0,
    "p99_over_median": 2.0,
    "compiled_sim_realtime_factor": 40.0,
}
"""The per-step speed targets (ratios measured in the same run): numpy closed form ≤ 15·T0, compiled
closed form ≤ 2.5·T0, compiled QP with torque, rate and joint limits ≤ 4·T0 (the best QP with the
FR3's limits ≤ 7·T0), p99 ≤ 2× median for the compiled paths, the compiled closed-loop spiral
(controller, safety layer, log, MuJoCo) ≥ 40× real time. The worst-case solve time of every QP
backend is measured on fuzzed states by ``benchmarks/qp_worst_case.py`` (CPU time), not here."""

STACK_BACKENDS = ("closed-form", "closed-form-compiled", "qp-compiled-daqp")
"""Backends timed on the paper's stack and on a 4-level one (the QP with the robot's four limits)."""

SKIPPED = {
    "qp-casadi-highs": "single solves of this 17-variable QP took from 0.3 s to over 40 s (HiGHS QP active set, "
                    "iteration counts in the millions) in a trial run: unusable at 1 kHz; --include-slow times it",
}
"""Backends left out of the default run, with the reason (seen, not guessed)."""

LIMIT_VARIANTS = ("off", "inactive", "active")
"""QP limits: none; torque + rate + joint limits of the FR3 (not binding on the spiral); the torque
box scaled down until it binds on part of the spiral."""


@dataclass
class BenchSettings:
    """What to run. steps: replayed states per backend (consecutive, from ``start_time`` [s]);
    sim_duration [s] of the throughput runs (backends slower than ``slow_step_us`` per step are
    simulated for ``slow_sim_duration`` instead); budget_s: wall-time cap of one replay; arms:
    scaling sizes; passes: replays per backend in the stack table (for the per-state best)."""

    steps: int = 4000
    start_time: float = 2.0
    sim_duration: float = 20.0
    slow_sim_duration: float = 1.0
    slow_step_us: float = 250.0
    budget_s: float = 8.0
    arms: tuple[int, ...] = (1, 2, 3)
    scaling_steps: int = 3000
    passes: int = 3
    qp: bool = True
    include_slow: bool = False
    progress: bool = True

    @classmethod
    def quick(cls) -> BenchSettings:
        return cls(steps=800, sim_duration=2.0, slow_sim_duration=0.5, scaling_steps=600, budget_s=2.0, passes=2)


# ---- timing on replayed states ---------------------------------------------------------------


@dataclass
class States:
    """Replayed states: q [rad], dq [rad/s] of shape (N, n), t [s] of shape (N,)."""

    q: np.ndarray
    dq: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def tiled(self, arms: int) -> States:
        """The same states for ``arms`` identical arms side by side."""
        return States(np.tile(self.q, arms), np.tile(self.dq, arms), self.t)


@dataclass
class StepTimes:
    """Per-step times [µs] of one controller on the replayed states, its torques and statuses."""

    terms: np.ndarray
    assembly: np.ndarray
    solve: np.ndarray
    tau: np.ndarray
    status: list[str]
    failed_stage: np.ndarray
    compute_all_terms: np.ndarray

    @property
    def step(self) -> np.ndarray:
        return self.terms + self.assembly + self.solve


def time_steps(
    controller: Controller, states: States, desc: str = "", progress: bool = True, budget_s: float | None = None
) -> StepTimes:
    """Replay ``states`` through ``controller`` and time each part of every step [µs].

    Right before each step, ``pin.computeAllTerms`` alone is timed on the same state (own Data), so
    that T0 sees the same machine conditions as the step it is compared with: on these noisy
    machines the speed drifts by up to 1.5× within seconds. With ``budget_s`` the replay stops
    after that much wall time (at least 100 steps): slow backends are timed on the first states.
    """
    n, count = controller.robot.n, len(states)
    parts = np.zeros((count, 4))
    tau = np.zeros((count, n))
    status: list[str] = []
    failed = np.zeros(count, dtype=bool)
    deadline = time.perf_counter() + budget_s if budget_s else float("inf")
    gc.collect()
    gc.disable()  # as timeit does: a collection pause is not the step's cost
    try:
        done = _replay(controller, states, parts, tau, status, failed, deadline, desc, progress)
    finally:
        gc.enable()
    parts = parts[:done] * 1e6
    return StepTimes(parts[:, 0], parts[:, 1], parts[:, 2], tau[:done], status, failed[:done], parts[:, 3])


def _replay(controller: Controller, states: States, parts: np.ndarray, tau: np.ndarray, status: list,
            failed: np.ndarray, deadline: float, desc: str, progress: bool) -> int:
    """The timed loop of :func:`time_steps`; returns the number of steps done."""
    model, count = controller.robot.model, len(states)
    t0_data = model.createData()
    terms, stack, backend = controller.terms, controller.stack, controller.backend
    compiled = backend.capabilities.compiled  # the whole step is one Function call
    clock = time.perf_counter
    done = count
    for k in tqdm(range(count), desc=desc, disable=not progress, leave=False, mininterval=0.5):
        if k >= 100 and clock() > deadline:
            done = k
            break
        q, dq, t = states.q[k], states.dq[k], float(states.t[k])
        z = clock()
        pin.computeAllTerms(model, t0_data, q, dq)
        a = clock()
        if compiled:  # not split: terms, rows and law are one step (reported as "solve")
            b = c = a
            tau[k] = backend.step(terms, stack, q, dq, t)
        else:
            terms.update(q, dq, t)
            b = clock()
            problem = stack.evaluate(terms)
            c = clock()
            tau[k] = backend.solve(problem)
        d = clock()
        parts[k] = (b - a, c - b, d - c, a - z)
        status.append(backend.status)
        failed[k] = any(not ok for _, ok in getattr(backend, "stage_log", ()))
    return done


def time_compute_all_terms(model: pin.Model, states: States) -> np.ndarray:
    """Per-call time [µs] of ``pin.computeAllTerms`` alone on ``states``."""
    data = model.createData()
    out = np.zeros(len(states))
    clock = time.perf_counter
    for k in range(len(states)):
        q, dq = states.q[k], states.dq[k]
        a = clock()
        pin.computeAllTerms(model, data, q, dq)
        out[k] = clock() - a
    return out * 1e6


def summary(times: StepTimes, reference_tau: np.ndarray | None) -> dict:
    """The bench.json entry of one timed run; ratios are to this run's own T0."""
    step = times.step
    t0 = float(np.median(times.compute_all_terms))
    median, p99 = float(np.median(step)), float(np.percentile(step, 99))
    entry = {
        "steps_timed": len(step),
        "step_median_us": median,
        "step_p99_us": p99,
        "step_max_us": float(step.max()),
        "terms_median_us": float(np.median(times.terms)),
        "assembly_median_us": float(np.median(times.assembly)),
        "solve_median_us": float(np.median(times.solve)),
        "solve_p99_us": float(np.percentile(times.solve, 99)),
        "T0_us": t0,
        "T0_p99_over_median": float(np.percentile(times.compute_all_terms, 99)) / t0,  # the machine's own noise
        "step_over_T0": median / t0,
        "p99_over_median": p99 / median,
        "status_counts": dict(Counter(times.status)),
        "steps_with_failed_stage": int(times.failed_stage.sum()),
        "max_rel_diff_vs_closed_form": None,
        # steps on which some QP stage failed (infeasible, iteration cap or rejected answer)
        "infeasible_step_max_us": float(step[times.failed_stage].max()) if times.failed_stage.any() else None,
        "sim_realtime_factor": None,
    }
    if reference_tau is not None:
        scale = np.maximum(np.abs(reference_tau).max(axis=1), 1.0)
        reference_tau = reference_tau[: len(step)]
        scale = scale[: len(step)]
        entry["max_rel_diff_vs_closed_form"] = float((np.abs(times.tau - reference_tau).max(axis=1) / scale).max())
    return entry


# ---- backends --------------------------------------------------------------------------------


def qp_backends() -> dict[str, Callable[..., Backend]]:
    """Factories ``options -> Backend`` of every QP backend of the registry, by its table name."""
    return {name: e.build for name, e in backends().items() if e.qp}


def limit_options(variant: str, limits: JointLimits, active_scale: float) -> dict:
    """Backend keywords of a limits variant ("off", "inactive", "active", "infeasible").

    "infeasible": a torque box far too small for the spiral, and each step first tries the QP with
    every row hard, so that every step meets an infeasible QP before the weighted one."""
    if variant == "off":
        return {"limits": []}
    if variant == "inactive":
        return {"limits": limits}
    if variant == "active":
        return {"limits": limits.scaled_torque(active_scale)}
    if variant == "infeasible":
        # hard_first: every step first tries all rows hard, which this box makes infeasible
        return {"limits": limits.scaled_torque(0.1 * active_scale), "hard_first": True}
    raise ValueError(variant)


# ---- multi-arm scaling -----------------------------------------------------------------------


ARM_SPACING = 0.8
"""Distance between neighbouring arm bases along y [m] in the scaling platforms."""


def bench_platform(arms: int, tool_mass: float = 0.2) -> Platform:
    """``arms`` Pandas (catalog ``panda``: FR3 limits, the default tool of ``tool_mass`` [kg]) named
    arm0, arm1, …, bases ARM_SPACING apart along y (:mod:`rcmqp.model.platform`)."""
    return Platform.build([ArmSpec(f"arm{i}", "panda", tool=default_tool("panda", tool_mass),
                                   base=placement((0.0, ARM_SPACING * i, 0.0))) for i in range(arms)])


def bench_stack(platform: Platform, scenario: SpiralScenario, elbow: bool = False) -> TaskStack:
    """:func:`rcmqp.app.platform.platform_stack` with each arm's trocar from the scenario's α and
    its own tip spiral; with ``elbow``, a 2-row line task per arm (its ``panda_link4`` frame held on
    its initial z-axis) in the tip level."""
    terms = ModelTerms(platform)
    frames = {a.name: (terms.require(a.ref_frame), terms.require(a.tip_frame), terms.require(a.frame("panda_link4")))
              for a in platform.arms}
    terms.update(platform.q0, np.zeros(platform.n), 0.0)
    trocars, references, elbows = {}, {}, []
    for a in platform.arms:
        ref, tip, link4 = (terms.frame(i).position.copy() for i in frames[a.name])  # views of terms' Data
        trocars[a.name] = FixedPoint(tip + scenario.alpha * (ref - tip))
        references[a.name] = Spiral(tip, scenario.radius, scenario.pitch, scenario.turns,
                                    profile=TrapezoidalProfile(scenario.duration))
        if elbow:
            elbows.append(RCM(FixedPoint(link4), kp=200.0, frame=a.frame("panda_link4"), name=f"elbow_line_{a.name}"))
    stack = platform_stack(platform, trocars, references, scenario.kp_rcm, scenario.kp_tip,
                           NullSpaceImpedance(kp=scenario.kp_null))
    if elbows:
        stack = TaskStack([stack.levels[0], stack.levels[1] + elbows, stack.posture])
    return stack


# ---- machine ---------------------------------------------------------------------------------


def machine_info() -> dict:
    """CPU model, core count, OS and package versions."""
    cpu = platform.processor() or ""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        cpu = next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")), cpu)
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {}
    for pkg in ("numpy", "pin", "proxsuite", "qpsolvers", "casadi", "mujoco", "daqp", "quadprog", "osqp", "piqp",
                "clarabel", "scipy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {
        "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
        "load_average_at_start": list(os.getloadavg()), "versions": versions,
    }


# ---- the run ---------------------------------------------------------------------------------


def _bar(total: int, desc: str, progress: bool):
    return tqdm(total=total, desc=desc, disable=not progress, unit="run")


def run_benchmarks(settings: BenchSettings) -> dict:
    """Everything in bench.json."""
    progress = settings.progress
    started = time.perf_counter()
    result: dict = {"machine": machine_info(), "settings": settings.__dict__ | {"arms": list(settings.arms)},
                    "targets": TARGETS}

    # 1. The spiral once with the closed form: the replayed states and the closed form's throughput.
    scenario = SpiralScenario(duration=20.0)
    sim_scenario = replace(scenario, duration=settings.sim_duration) if settings.sim_duration < 20.0 else scenario
    if progress:
        print("simulating the spiral with the closed form (states to replay, throughput)")
    arrays, metrics = simulate(scenario, ClosedForm(), progress=progress)
    first = round(settings.start_time / scenario.dt)
    sl = slice(first, first + settings.steps)
    states = States(arrays["q"][sl], arrays["dq"][sl], arrays["t"][sl])
    cf_rtf = scenario.duration / metrics["wall_time_s"]
    if sim_scenario is not scenario:
        _, m = simulate(sim_scenario, ClosedForm(), progress=False)
        cf_rtf = sim_scenario.duration / m["wall_time_s"]

    robot = scenario.robot()
    gc.collect()
    t0_times = time_compute_all_terms(robot.model, states)
    result["T0_standalone_us"] = float(np.median(t0_times))
    result["T0_standalone_p99_us"] = float(np.percentile(t0_times, 99))
    result["states"] = {"count": len(states), "t_from_s": float(states.t[0]), "t_to_s": float(states.t[-1])}

    def controller(backend: Backend) -> Controller:
        ctrl = Controller(robot, scenario.stack(robot), backend)
        ctrl.reset(scenario.q0)
        return ctrl

    backends: dict[str, dict] = {}
    cf_times = time_steps(controller(ClosedForm()), states, "closed-form", progress)
    reference = cf_times.tau
    result["T0_us"] = float(np.median(cf_times.compute_all_terms))
    backends["closed-form"] = summary(cf_times, None) | {"max_rel_diff_vs_closed_form": 0.0,
                                                             "sim_realtime_factor": cf_rtf}
    # the compiled closed form (one casadi Function per step; JIT-compiled when a C compiler exists)
    compiled = CompiledClosedForm()
    cc_times = time_steps(controller(compiled), states, "closed-form-compiled", progress)
    _, m = simulate(sim_scenario, CompiledClosedForm(), progress=False)
    backends["closed-form-compiled"] = summary(cc_times, reference) | {
        "sim_realtime_factor": sim_scenario.duration / m["wall_time_s"], "sim_duration_s": sim_scenario.duration,
        "jit": compiled.jit_active}
    # T0 again after the backends run, to see drift of the machine during the run
    t0_after: list[float] = []

    # 2. QP backends with their limits variants, accuracy and infeasible steps.
    factories = qp_backends() if settings.qp else {}
    result["qp_backends_available"] = sorted(factories)
    if not settings.include_slow:
        result["skipped"] = {k: v for k, v in SKIPPED.items() if k in factories}
        factories = {k: v for k, v in factories.items() if k not in SKIPPED}
    ratio = np.abs(reference).max(axis=0) / robot.limits.tau_max
    active_scale = 0.8 * float(ratio.max())
    result["active_torque_limit_scale"] = active_scale
    result["infeasible_torque_limit_scale"] = 0.1 * active_scale
    variants = (*LIMIT_VARIANTS, "infeasible")
    bar = _bar(len(factories) * len(variants), "QP backends", progress)
    for name, factory in factories.items():
        infeasible_max = None
        for variant in variants:
            key = f"{name} [limits {variant}]"
            bar.set_postfix_str(key)
            try:
                backend = factory(**limit_options(variant, robot.limits, active_scale))
                times = time_steps(controller(backend), states, key, progress=False, budget_s=settings.budget_s)
            except Exception as err:  # a failing backend is recorded, not fatal
                backends[key] = {"error": f"{type(err).__name__}: {err}"}
                bar.update(1)
                continue
            entry = summary(times, reference)
            if entry["infeasible_step_max_us"] is not None:
                infeasible_max = max(infeasible_max or 0.0, entry["infeasible_step_max_us"])
            backends[key] = entry
            bar.update(1)
        for variant in variants:
            entry = backends.get(f"{name} [limits {variant}]", {})
            if "error" not in entry and entry:
                entry["infeasible_step_max_us"] = infeasible_max
        t0_after.append(float(np.median(time_compute_all_terms(robot.model, states))))
    bar.close()
    if t0_after:
        result["T0_during_qp_us"] = {"min": min(t0_after), "max": max(t0_after)}

    # 3. Throughput: the spiral in simulation with each QP backend (default limits).
    bar = _bar(len(factories), "simulation throughput", progress)
    for name, factory in factories.items():
        key = f"{name} [limits inactive]"
        entry = backends.get(key, {})
        if "error" in entry or not entry:
            bar.update(1)
            continue
        slow = entry["step_median_us"] > settings.slow_step_us
        duration = settings.slow_sim_duration if slow else settings.sim_duration
        try:
            _, m = simulate(replace(scenario, duration=duration), factory(limits=robot.limits), progress=False)
            entry["sim_realtime_factor"] = duration / m["wall_time_s"]
            entry["sim_duration_s"] = duration
        except Exception as err:
            entry["sim_error"] = f"{type(err).__name__}: {err}"
        bar.update(1)
    bar.close()
    backends["closed-form"]["sim_duration_s"] = sim_scenario.duration
    # the closed form once more at the end: how much the machine drifted during the run
    again = summary(time_steps(controller(ClosedForm()), states, "closed-form again", progress), reference)
    backends["closed-form (again, at the end)"] = again
    result["backends"] = backends

    # 4. Scaling: 1, 2, 3 arms in one model; 2 tasks per arm (RCM, tip) and 3 (+ elbow line).
    result["stacks"] = stack_rows(settings, scenario, states)
    result["scaling"] = scaling(settings, scenario, arrays, factories)
    result["wall_time_s"] = time.perf_counter() - started
    result["ratios"] = ratios(result)
    return result


SCALING_BACKENDS = ("closed-form", "closed-form-compiled", "qp-proxsuite", "qp-compiled-daqp")
"""Backends timed on 1..3 arms: the closed form (numpy and compiled) and QPs with the FR3 limits."""


def scaling(settings: BenchSettings, scenario: SpiralScenario, arrays: dict, factories: dict) -> list[dict]:
    """The closed form (numpy and compiled) and, if present, warm proxsuite and the compiled QP
    with limits on 1..3 arms in one platform model; ratios to that platform's own T0."""
    first = round(settings.start_time / scenario.dt)
    sl = slice(first, first + settings.scaling_steps)
    base = States(arrays["q"][sl], arrays["dq"][sl], arrays["t"][sl])
    rows = []
    cases = [(a, e) for a in settings.arms for e in (False, True)]
    for arms, elbow in tqdm(cases, desc="scaling", disable=not settings.progress):
        robot = bench_platform(arms, scenario.tool_mass)
        states = base.tiled(arms)
        row = {"arms": arms, "joints": robot.n, "tasks_per_arm": 3 if elbow else 2}
        reference = None
        for name in SCALING_BACKENDS:
            if name not in ("closed-form", "closed-form-compiled") and name not in factories:
                continue
            try:
                if name == "closed-form":
                    backend: Backend = ClosedForm()
                elif name == "closed-form-compiled":
                    backend = CompiledClosedForm()
                else:
                    backend = factories[name](limits=robot.limits)
                ctrl = Controller(robot, bench_stack(robot, scenario, elbow), backend)
                ctrl.reset(robot.q0)
                times = time_steps(ctrl, states, progress=False, budget_s=settings.budget_s)
            except Exception as err:
                row[name] = {"error": f"{type(err).__name__}: {err}"}
                continue
            if reference is None:
                reference = times.tau
            entry = summary(times, reference)
            row.setdefault("T0_us", entry["T0_us"])
            row[name] = {k: entry[k] for k in ("T0_us", "step_median_us", "step_p99_us", "terms_median_us",
                                               "assembly_median_us", "solve_median_us", "step_over_T0",
                                               "max_rel_diff_vs_closed_form", "status_counts")}
        rows.append(row)
    return rows


def four_level_stack(robot, scenario: SpiralScenario, third: str = "elbow") -> TaskStack:
    """RCM; tip; a third level; posture. ``third``: "elbow" (the panda_link4 height held where it
    starts: near-singular below RCM and tip on some spiral states, where it is damped) or "roll"
    (the tool's roll about its shaft held where it starts: always free below RCM and tip)."""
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


def best_of_passes(passes: list[StepTimes]) -> dict:
    """p99/median of the per-state minimum over identical replays, for the step and for T0.

    A preemption or cache miss caused by the rest of the machine hits one pass at a given state,
    rarely all of them; a state that is slow in every pass is slow because of its own work (a
    damped level, a solver run). ``torque_spread`` is the largest torque difference between the
    passes [N m]: 0 when the replays computed the same steps."""
    step = np.min([p.step for p in passes], axis=0)
    t0 = np.min([p.compute_all_terms for p in passes], axis=0)
    spread = max(float(np.abs(p.tau - passes[0].tau).max()) for p in passes)
    return {"passes": len(passes),
            "best_p99_over_median": float(np.percentile(step, 99) / np.median(step)),
            "T0_best_p99_over_median": float(np.percentile(t0, 99) / np.median(t0)),
            "torque_spread": spread}


def stack_rows(settings: BenchSettings, scenario: SpiralScenario, states: States) -> list[dict]:
    """The numpy and compiled closed forms and the compiled QP with limits on the paper's stack
    (RCM; tip; posture) and on two 4-level stacks (RCM; tip; elbow height or tool roll; posture), over the
    replayed spiral states; ratios to T0 timed right before each step. Each backend replays the
    states ``settings.passes`` times from a fresh controller; the median and p99 are the first
    pass's, :func:`best_of_passes` adds the per-state best."""
    robot = scenario.robot()
    rows = []
    stacks = (("paper (2 levels)", scenario.stack),
              ("4 levels (elbow)", lambda r: four_level_stack(r, scenario, "elbow")),
              ("4 levels (roll)", lambda r: four_level_stack(r, scenario, "roll")))
    for label, make_stack in stacks:
        row = {"stack": label}
        reference = None
        for name in STACK_BACKENDS:
            try:
                passes = []
                for k in range(settings.passes):
                    ctrl = Controller(robot, make_stack(robot), make_backend(name))
                    ctrl.reset(scenario.q0)
                    passes.append(time_steps(ctrl, states, f"{label}: {name} ({k + 1}/{settings.passes})",
                                             settings.progress))
            except Exception as err:  # recorded, not fatal
                row[name] = {"error": f"{type(err).__name__}: {err}"}
                continue
            times = passes[0]
            reference = times.tau if reference is None else reference
            entry = summary(times, reference)
            row[name] = {k: entry[k] for k in ("T0_us", "T0_p99_over_median", "step_median_us", "step_p99_us",
                                               "step_over_T0", "p99_over_median", "max_rel_diff_vs_closed_form",
                                               "status_counts")} | best_of_passes(passes)
        rows.append(row)
    return rows


def ratios(result: dict) -> dict:
    """Each target's measured value and whether it is met."""
    b = result["backends"]
    cf = b["closed-form"]
    qp_inactive = {k: v for k, v in b.items() if k.endswith("[limits inactive]") and "error" not in v}
    best_qp = min(qp_inactive.items(), key=lambda kv: kv[1]["step_over_T0"], default=None)
    out = {
        # conservative: to the smaller of the interleaved T0 and T0 timed alone in its own loop
        "closed_form_step_over_T0": {"value": cf["step_median_us"] / min(cf["T0_us"], result["T0_standalone_us"]),
                                     "interleaved": cf["step_over_T0"], "target": TARGETS["closed_form_step_over_T0"]},
    }
    cc = b.get("closed-form-compiled")
    if cc is not None and "error" not in cc:
        out["compiled_closed_form_step_over_T0"] = {
            "value": cc["step_median_us"] / min(cc["T0_us"], result["T0_standalone_us"]),
            "interleaved": cc["step_over_T0"], "target": TARGETS["compiled_closed_form_step_over_T0"]}
        out["compiled_closed_form_p99_over_median"] = {
            "value": cc["p99_over_median"], "noise": cc["T0_p99_over_median"], "target": TARGETS["p99_over_median"]}
        out["compiled_closed_form_sim_realtime_factor"] = {
            "value": cc["sim_realtime_factor"], "target": TARGETS["compiled_sim_realtime_factor"], "larger": True}
    for row in result.get("stacks", []):
        for name, target in (("closed-form", "closed_form_step_over_T0"),
                             ("closed-form-compiled", "compiled_closed_form_step_over_T0"),
                             ("qp-compiled-daqp", "compiled_qp_step_over_T0")):
            e = row.get(name, {})
            if "error" not in e and e:
                out[f"{row['stack']}: {name} step/T0"] = {"value": e["step_over_T0"], "target": TARGETS[target]}
                if name != "closed-form":  # the p99 target is the compiled paths'
                    out[f"{row['stack']}: {name} p99/median"] = {
                        "value": e["p99_over_median"], "noise": e["T0_p99_over_median"],
                        "best": e.get("best_p99_over_median"), "best_noise": e.get("T0_best_p99_over_median"),
                        "target": TARGETS["p99_over_median"]}
    if best_qp is not None:
        out["best_qp_with_limits_step_over_T0"] = {"value": best_qp[1]["step_over_T0"], "backend": best_qp[0],
                                                   "target": TARGETS["qp_limits_step_over_T0"]}
    for v in out.values():
        v["met"] = bool(v["value"] >= v["target"]) if v.get("larger") else bool(v["value"] <= v["target"])
        if v.get("best") is not None:
            v["best_met"] = bool(v["best"] <= v["target"])
    return out


# ---- output ----------------------------------------------------------------------------------


def _f(x, digits: int = 1) -> str:
    if x is None:
        return "–"
    if isinstance(x, float) and abs(x) < 1e-2 and x != 0:
        return f"{x:.1e}"
    return f"{x:.{digits}f}"


def markdown(result: dict) -> str:
    """bench.md: machine, T0, the per-backend table, scaling and the targets."""
    m = result["machine"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; Python {m['python']}, "
        f"pinocchio {m['versions'].get('pin', '?')}, numpy {m['versions'].get('numpy', '?')}. "
        f"Load average at start {', '.join(f'{x:.1f}' for x in m['load_average_at_start'])}.",
        "",
        f"T0 (median `pin.computeAllTerms`, Panda + tool, same states, timed before each closed-form step) = "
        f"**{result['T0_us']:.2f} µs** (alone: {result['T0_standalone_us']:.2f} µs); ×T0 below is to each run's own "
        "interleaved T0; "
        f"{result['states']['count']} consecutive spiral states from t = {result['states']['t_from_s']:.1f} s.",
        "",
        "| backend [limits] | step median [µs] | p99 [µs] | max [µs] | ×T0 | p99/median | terms | assembly | solve "
        "| max rel. diff vs closed form | infeasible step max [µs] | sim RTF |",
        "|" + "---|" * 12,
    ]
    for name, e in result["backends"].items():
        if "error" in e:
            lines.append(f"| {name} | error: {e['error'][:80]} |" + " |" * 10)
            continue
        lines.append(
            f"| {name} | {_f(e['step_median_us'])} | {_f(e['step_p99_us'])} | {_f(e['step_max_us'], 0)} | "
            f"{_f(e['step_over_T0'])} | {_f(e['p99_over_median'], 2)} | {_f(e['terms_median_us'])} | "
            f"{_f(e['assembly_median_us'])} | {_f(e['solve_median_us'])} | {_f(e['max_rel_diff_vs_closed_form'])} | "
            f"{_f(e['infeasible_step_max_us'], 0)} | {_f(e['sim_realtime_factor'])} |"
        )
    lines += ["", "Scaling (arms in one platform model; tasks per arm: RCM + tip, or + an elbow line task; "
              "×T0 to that model's own T0):", "",
              "| arms | joints | tasks/arm | T0 [µs] | "
              + " | ".join(f"{b} median [µs] | ×T0" for b in SCALING_BACKENDS) + " |",
              "|" + "---|" * (4 + 2 * len(SCALING_BACKENDS))]
    for row in result["scaling"]:
        cells = []
        for b in SCALING_BACKENDS:
            e = row.get(b, {})
            cells += ["error" if "error" in e else _f(e.get("step_median_us")), _f(e.get("step_over_T0"))]
        t0 = row.get("T0_us", float("nan"))
        head = f"| {row['arms']} | {row['joints']} | {row['tasks_per_arm']} | {t0:.2f} | "
        lines.append(head + " | ".join(cells) + " |")
    lines += ["", "Stacks (replayed spiral states; ×T0 to T0 timed right before each step):", "",
              "| stack | " + " | ".join(f"{b} median [µs] | p99 [µs] | ×T0" for b in STACK_BACKENDS) + " |",
              "|" + "---|" * (1 + 3 * len(STACK_BACKENDS))]
    for row in result.get("stacks", []):
        cells = []
        for b in STACK_BACKENDS:
            e = row.get(b, {})
            cells += (["error", "", ""] if "error" in e or not e else
                      [_f(e["step_median_us"]), _f(e["step_p99_us"]), _f(e["step_over_T0"])])
        lines.append(f"| {row['stack']} | " + " | ".join(cells) + " |")
    lines += ["", "Targets (for p99/median, the machine's own noise: T0's p99/median in the same replay; "
              "\"best of passes\": over the per-state fastest of the replays, and T0's the same way):", "",
              "| target | measured | limit | met | T0 p99/median | best of passes | met | T0 best of passes |",
              "|---|---|---|---|---|---|---|---|"]
    for name, r in result["ratios"].items():
        extra = f" ({r['backend']})" if "backend" in r else ""
        best = ([_f(r["best"], 2), "yes" if r["best_met"] else "no", _f(r["best_noise"], 2)]
                if r.get("best") is not None else ["–", "–", "–"])
        lines.append(f"| {name}{extra} | {_f(r['value'], 2)} | {'≥' if r.get('larger') else '≤'} {r['target']} | "
                     f"{'yes' if r['met'] else 'no'} | {_f(r.get('noise'), 2)} | " + " | ".join(best) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rcmqp bench`` and benchmarks/bench.py."""
    p.add_argument("--out", required=True, help="output directory for bench.json and bench.md")
    p.add_argument("--quick", action="store_true", help="short run (~1-2 min): fewer states, 2 s simulations")
    p.add_argument("--steps", type=int, default=None, help="replayed states per backend (default 4000)")
    p.add_argument("--no-qp", action="store_true", help="closed form only")
    p.add_argument("--include-slow", action="store_true", help="also time backends skipped by default (casadi highs)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def run_from_args(args: argparse.Namespace) -> int:
    settings = BenchSettings.quick() if args.quick else BenchSettings()
    if args.steps:
        settings.steps = args.steps
    settings.qp = not args.no_qp
    settings.include_slow = args.include_slow
    settings.progress = not args.no_progress
    result = run_benchmarks(settings)
    out = Path(args.out)
    write_json(out / "bench.json", result)
    (out / "bench.md").write_text(markdown(result))
    print(markdown(result))
    print(f"wrote {out / 'bench.json'} and {out / 'bench.md'} in {result['wall_time_s']:.0f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


__all__ = ["BenchSettings", "bench_platform", "bench_stack", "main", "run_benchmarks"]
