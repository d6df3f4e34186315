"""Where the time of one closed-loop simulation step goes: ``python benchmarks/loop_profile.py``.

Builds the spiral scenario (default: compiled closed form, no tissue; ``--tissue`` turns on the
CLI's default 300 N/m, 5 N s/m), runs the calls of :func:`rcmqp.runtime.loop.run_loop`'s body for
``--steps`` steps with a clock read between the parts, and prints the median and p99 of each part
[µs]; then times MuJoCo's ``mj_step`` alone on the simulated (bare) model and on the drawn scenes,
and the whole ``run_loop`` unprofiled (``--repeat`` times: best and median), whose real-time
factor is what ``rcmqp bench`` reports.
Timings are noisy on a shared machine: repeat them, and compare parts measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.controller import valid_state
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.sim.scene import build_scene
from rcmqp.solvers.registry import make_backend

PARTS = ("read", "state check (safety layer + controller)", "controller step (command without gravity)",
         "safety filter", "write (Simulation.step)", "command_sent", "log record", "task-space monitor",
         "watchdog")


def scenario_of(args: argparse.Namespace, duration: float = 20.0) -> SpiralScenario:
    tissue = (300.0, 5.0) if args.tissue else (0.0, 0.0)
    return SpiralScenario(duration=duration, tissue_stiffness=tissue[0], tissue_damping=tissue[1])


def profile_parts(scenario: SpiralScenario, backend: str, steps: int) -> dict[str, np.ndarray]:
    """Each part of the loop body, timed per step [s] (run_loop's calls, clocked in between)."""
    controller, simulation = scenario.build(make_backend(backend, robot=scenario.robot()))
    io = SimulatedRobot(simulation)
    safety = SafetyLayer.from_limits(controller.robot.limits, ramp_time=0.0)
    safety.reset()
    log = RunLog()
    n = controller.robot.n
    command_sent = controller.command_sent
    times = np.zeros((steps, len(PARTS)))
    clock = time.perf_counter
    dt = io.dt
    for k in range(steps):
        c0 = clock()
        q, dq, t = io.read()
        c1 = clock()
        if not valid_state(n, q, dq, t):  # run_loop then asks the safety layer and the controller why
            raise RuntimeError(f"invalid state at step {k}")
        c2 = clock()
        command = controller.command(q, dq, t, check=False)
        c3 = clock()
        command = safety.filter(command, k, dt, controller.problem.g)
        c4 = clock()
        io.write(command)
        c5 = clock()
        command_sent(command)
        c6 = clock()
        log.record(k, controller, command, c3 - c2, io)
        c7 = clock()
        safety.monitor.check(*log.monitored())
        c8 = clock()
        safety.watch(c4 - c1, c8 - c1, None)
        c9 = clock()
        times[k] = np.diff([c0, c1, c2, c3, c4, c5, c6, c7, c8, c9])
    return {name: times[:, i] for i, name in enumerate(PARTS)} | {"sum of the parts": times.sum(axis=1)}


def time_mj_step(model: mujoco.MjModel, q0: np.ndarray, steps: int) -> np.ndarray:
    """mj_step alone [s per step] from q0 with zero control (the arm compensates its gravity)."""
    data = mujoco.MjData(model)
    data.qpos[:] = q0
    mujoco.mj_forward(model, data)
    out = np.zeros(steps)
    clock = time.perf_counter
    for k in range(steps):
        start = clock()
        mujoco.mj_step(model, data)
        out[k] = clock() - start
    return out


def mj_variants(scenario: SpiralScenario, steps: int) -> dict[str, np.ndarray]:
    """mj_step on the simulated (bare) model and on the drawn scenes: what drawing would cost."""
    robot = scenario.robot()
    return {
        "bare model (as simulated)": time_mj_step(build_scene(robot, scenario.dt, visuals=False), scenario.q0, steps),
        "drawn, without the reference path": time_mj_step(build_scene(robot, scenario.dt), scenario.q0, steps),
        "drawn scene (the viewer's)": time_mj_step(
            build_scene(robot, scenario.dt, reference=scenario.reference_points(robot)), scenario.q0, steps),
    }


def whole_loop(scenario: SpiralScenario, backend: str) -> float:
    """Wall time [s] of run_loop over the scenario (as run_simulation measures it)."""
    controller, simulation = scenario.build(make_backend(backend, robot=scenario.robot()))
    log = RunLog()
    start = time.perf_counter()
    run_loop(controller, SimulatedRobot(simulation), scenario.steps, log, progress=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="closed-form-compiled")
    parser.add_argument("--steps", type=int, default=5000, help="profiled steps (from the spiral's start)")
    parser.add_argument("--duration", type=float, default=20.0, help="of the unprofiled whole loop [s]")
    parser.add_argument("--tissue", action="store_true", help="trocar tissue on (300 N/m, 5 N s/m)")
    parser.add_argument("--repeat", type=int, default=3, help="unprofiled whole-loop runs (best and median)")
    args = parser.parse_args()
    parts = profile_parts(scenario_of(args), args.backend, args.steps)
    print(f"loop parts over {args.steps} spiral steps, {args.backend} [µs]:   median      p99")
    for name, x in parts.items():
        print(f"  {name:44s} {np.median(x) * 1e6:8.2f} {np.percentile(x, 99) * 1e6:8.2f}")
    print("mj_step alone [µs]:")
    for name, x in mj_variants(scenario_of(args), args.steps).items():
        print(f"  {name:44s} {np.median(x) * 1e6:8.2f} {np.percentile(x, 99) * 1e6:8.2f}")
    whole = scenario_of(args, args.duration)
    walls = [whole_loop(whole, args.backend) for _ in range(args.repeat)]
    for what, wall in (("best", min(walls)), ("median", float(np.median(walls)))):
        print(f"run_loop over {args.duration:g} s, unprofiled, {what} of {args.repeat}: {wall:.3f} s wall, "
              f"{wall / whole.steps * 1e6:.1f} µs per step, real-time factor {args.duration / wall:.1f}")


if __name__ == "__main__":
    main()
