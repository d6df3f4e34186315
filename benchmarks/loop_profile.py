"""Where the time of one closed-loop simulation step goes: ``python benchmarks/loop_profile.py``.

Builds the spiral scenario (default: compiled closed form, no tissue), runs the same sequence of
calls as :func:`rcmqp.runtime.loop.run_loop` for ``--steps`` steps with a clock read between the
parts, and prints the median and p99 of each part [µs]; then times MuJoCo's ``mj_step`` alone on
the same scene (and on variants of it) and the whole ``run_loop`` unprofiled, whose real-time
factor is what ``rcmqp bench`` reports. Timings are noisy on a shared machine: repeat them.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, _worst_rcm, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks.rcm import RCM

PARTS = ("read", "check_state", "controller", "without_gravity", "safety_filter", "write", "command_sent",
         "log_record", "check_task", "watch")


def build(scenario: SpiralScenario, backend: str):
    controller, simulation = scenario.build(make_backend(backend, robot=scenario.robot()))
    return controller, simulation


def profile_parts(scenario: SpiralScenario, backend: str, steps: int) -> dict[str, np.ndarray]:
    """Each part of the loop body, timed per step [s] (the loop of run_loop, clocked in between)."""
    controller, simulation = build(scenario, backend)
    io = SimulatedRobot(simulation)
    safety = SafetyLayer.from_limits(controller.robot.limits, ramp_time=0.0)
    safety.reset()
    log = RunLog(steps, controller.robot.n, controller.problem_size_rcm())
    rcm_names = [task.name for task in controller.stack.row_tasks if isinstance(task, RCM)]
    times = np.zeros((steps, len(PARTS) + 1))
    clock = time.perf_counter
    dt = io.dt
    for k in range(steps):
        c0 = clock()
        q, dq, t = io.read()
        c1 = clock()
        safety.check_state(q, dq, t)
        c2 = clock()
        tau = controller(q, dq, t)  # (the loop holds t during a ramp-in: none here)
        c3 = clock()
        command = controller.torque_without_gravity(tau)
        c4 = clock()
        command = safety.filter(command, k, dt, controller.terms.g)
        c5 = clock()
        io.write(command)
        c6 = clock()
        controller.command_sent(command)
        c7 = clock()
        log.record(k, controller, command, c4 - c2, io)
        c8 = clock()
        safety.check_task(_worst_rcm(log, rcm_names, k), log.p_tip[k])
        c9 = clock()
        safety.watch(c5 - c1, c9 - c1, None)
        c10 = clock()
        times[k, :-1] = np.diff([c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10])
        times[k, -1] = c10 - c0
    return {name: times[:, i] for i, name in enumerate((*PARTS, "total"))}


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
    """mj_step on the simulated (bare) model and on the drawn scenes, what drawing would cost."""
    from rcmqp.sim.scene import build_scene

    robot = scenario.robot()
    return {
        "bare model (as simulated)": time_mj_step(build_scene(robot, scenario.dt, visuals=False), scenario.q0, steps),
        "drawn, without the reference path": time_mj_step(build_scene(robot, scenario.dt), scenario.q0, steps),
        "drawn scene (the viewer's)": time_mj_step(
            build_scene(robot, scenario.dt, reference=scenario.reference_points(robot)), scenario.q0, steps),
    }


def whole_loop(scenario: SpiralScenario, backend: str) -> float:
    """Wall time [s] of run_loop over the scenario (as run_simulation measures it)."""
    controller, simulation = build(scenario, backend)
    log = RunLog(scenario.steps, controller.robot.n, controller.problem_size_rcm())
    start = time.perf_counter()
    run_loop(controller, SimulatedRobot(simulation), scenario.steps, log, progress=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="closed-form-compiled")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--duration", type=float, default=20.0, help="of the unprofiled whole loop [s]")
    args = parser.parse_args()
    scenario = SpiralScenario()
    parts = profile_parts(scenario, args.backend, args.steps)
    print(f"loop parts over {args.steps} spiral steps, {args.backend} [µs]:   median     p99")
    for name, x in parts.items():
        print(f"  {name:28s} {np.median(x) * 1e6:8.2f} {np.percentile(x, 99) * 1e6:8.2f}")
    print(f"  {'sum of part medians':28s} {sum(np.median(x) for n, x in parts.items() if n != 'total') * 1e6:8.2f}")
    print("mj_step alone [µs]:                                median     p99")
    for name, x in mj_variants(scenario, args.steps).items():
        print(f"  {name:44s} {np.median(x) * 1e6:8.2f} {np.percentile(x, 99) * 1e6:8.2f}")
    wall = whole_loop(SpiralScenario(duration=args.duration), args.backend)
    steps = round(args.duration / scenario.dt)
    print(f"run_loop, {args.duration:g} s unprofiled: {wall:.3f} s wall, {wall / steps * 1e6:.1f} µs/step, "
          f"real-time factor {args.duration / wall:.1f}")


if __name__ == "__main__":
    main()
