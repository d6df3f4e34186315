"""Run a scenario in simulation, followed live in MuJoCo's viewer and/or on video, and write its metrics, time
series, plots and table."""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

from rcmqp.app.demand import spiral_demand
from rcmqp.app.kept import results_on_stop, written_on_stop
from rcmqp.app.plots import plot_run
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.io import write_json
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop_until_stopped, simulation_safety
from rcmqp.runtime.metrics import summarize
from rcmqp.sim.energy import EnergyAudit, energy_series, energy_summary
from rcmqp.sim.render import VideoSettings, render_video
from rcmqp.sim.scene import build_scene
from rcmqp.solvers.base import Backend


@dataclass(frozen=True)
class Watch:
    """``viewer``: show the run live (needs a display); ``video``: record it afterwards."""

    viewer: bool = False
    video: VideoSettings | None = None

    def for_case(self, name: str) -> Watch:
        """The settings for one of several runs: its own video file ``<stem>_<name>.mp4``."""
        return replace(self, video=self.video.with_suffix(name) if self.video else None)


def run_simulation(controller, io, simulation, scenario: SpiralScenario, progress: bool = True,
                   watch: Watch | None = None, limits: JointLimits | None = None, name: str = "") -> tuple[dict, dict]:
    """The demand check → loop → log → metrics path of every simulated run ``name``: (log arrays, metrics against
    ``limits``, default the robot's, with the reference's demand, the gains at the start and the steps the safety
    layer changed); a Ctrl-C or error in the loop goes on with them as its ``ran`` for the writers to keep."""
    demand = spiral_demand(scenario, controller.backend.capabilities.limits, limits, name)
    log = RunLog()
    if simulation.energy is None:  # every simulated run is audited (docs/energy.md)
        simulation.energy = EnergyAudit(simulation.model, simulation.data)
    safety = simulation_safety(controller)
    start = time.perf_counter()
    viewed = watch is not None and watch.viewer
    if viewed:  # in the live viewer, its window open for the loop
        from rcmqp.sim.viewer import ViewedRobot

        io = ViewedRobot(io, simulation, scenario.reference(simulation.robot))

    def results() -> tuple[dict, dict]:  # of the steps logged and the stop (its reason in the log)
        wall = time.perf_counter() - start
        arrays = log.arrays()
        metrics = summarize(arrays, scenario.dt, wall, controller.backend.name, scenario.alpha,
                            limits or controller.robot.limits)
        metrics.update(arm=scenario.arm(), reference_demand=demand,  # arm: the catalog name, or the file and its hash
                       safety_rate_limited_steps=safety.rate_limited_steps, safety_clipped_steps=safety.clipped_steps,
                       gains=scenario.gain_record())
        energy = energy_series(controller, simulation.energy, arrays, scenario.dt)
        arrays.update(energy)
        metrics["energy_j"] = energy_summary(energy, arrays)
        return arrays, metrics

    with results_on_stop(results), io if viewed else nullcontext():
        run_loop_until_stopped(controller, io, scenario.steps, log, progress, safety)
    return results()


def simulate(scenario: SpiralScenario, backend: Backend | None = None, progress: bool = True,
             limits: JointLimits | None = None, watch: Watch | None = None, name: str = "") -> tuple[dict, dict]:
    """Run the scenario; (log arrays, metrics against ``limits``, default the robot's). A run the safety layer stops
    returns what was logged up to the stop, with ``metrics["stop_reason"]`` and ``metrics["stop_step"]``."""
    controller, simulation = scenario.build(backend)
    return run_simulation(controller, SimulatedRobot(simulation), simulation, scenario, progress, watch, limits, name)


def metrics_table(rows: dict[str, dict]) -> str:
    """Markdown table of the headline metrics, one row per run (errors in mm)."""
    head = ("| run | tip error mean abs x/y/z [mm] | RCM residual mean abs [mm] | RCM max [mm] | "
            "torque mean abs [N m] | torque peak [N m] | torque rate mean [N m/s] | step median [µs] |")
    lines = [head, "|" + "---|" * 8]
    columns = (("tip_error_mean_abs_m", 1e3), ("rcm_residual_mean_abs_m", 1e3), ("rcm_residual_max_abs_m", 1e3),
               ("torque_mean_abs_nm", 1.0), ("torque_peak_nm", 1.0), ("torque_rate_mean_abs_nm_s", 1.0))
    for name, m in rows.items():
        cells = [_cell(m[key], scale) for key, scale in columns] + [_cell(m["control_step_median_us"], 1.0, ".0f")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cell(value, scale: float, spec: str = ".3g") -> str:
    """A number or list of numbers (joined by /) times ``scale``; — for none (a run stopped before its first step)."""
    if value is None:
        return "—"
    return "/".join(format(v * scale, spec) for v in (value if isinstance(value, list) else [value]))


def run_and_write(
    scenario: SpiralScenario, out: str | Path, backend: Backend | None = None, progress: bool = True,
    name: str = "spiral", limits: JointLimits | None = None, watch: Watch | None = None,
) -> dict:
    """Simulate and write metrics.json, log.npz, table.md and PNG plots into ``out`` (and the video
    ``watch`` asks for)."""
    out = Path(out)
    with written_on_stop(lambda arrays, metrics: write_run(out, name, scenario, arrays, metrics,
                                                          f"{name} α={scenario.alpha} (stopped)")):  # no video
        arrays, metrics = simulate(scenario, backend, progress, limits, watch, name)
    write_run(out, name, scenario, arrays, metrics, f"{name} α={scenario.alpha} ({metrics['controller']})", watch,
              progress)
    return metrics


def write_run(out: Path, name: str, scenario: SpiralScenario, arrays: dict, metrics: dict, title: str,
              watch: Watch | None = None, progress: bool = True) -> None:
    """Write log.npz, metrics.json, table.md, the plots of run ``name`` and the video ``watch`` asks for in ``out``."""
    RunLog.save_arrays(arrays, out / "log.npz", scenario.robot().joint_names)
    write_json(out / "metrics.json", metrics)
    (out / "table.md").write_text(metrics_table({name: metrics}))
    if metrics["steps"]:  # nothing to draw of a run stopped before its first step
        plot_run(arrays, out, title=title)
        if watch is not None and watch.video is not None:
            robot = scenario.robot()
            model = build_scene(robot, scenario.dt, reference=scenario.reference_points(robot))
            render_video(model, arrays, watch.video, scenario.reference(robot), title, progress)
