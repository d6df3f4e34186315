"""The run log holds each step's problem numbers bit for bit, in memory and streamed to HDF5, over
chunk boundaries and when a backend hands out a new problem object; a stack without an RCM task
runs through the loop, the log, the metrics and the plots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rcmqp.app.plots import plot_run
from rcmqp.app.scenarios import SpiralScenario, posture
from rcmqp.formulation.stack import TaskStack
from rcmqp.runtime import metrics
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog, worst_residual
from rcmqp.runtime.logfile import CHUNK, iter_blocks, read_log
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.metrics import summarize
from rcmqp.runtime.safety import TaskSpaceMonitor
from rcmqp.sim.simulation import Simulation
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.observer import ObservedBackend
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks import TipTracking

SCENARIO = SpiralScenario(duration=8.0, tissue_stiffness=300.0, tissue_damping=5.0)
STEPS = CHUNK + 150  # one full chunk and a part of the next


class SwitchingProblem(CompiledClosedForm):
    """The compiled closed form that, from step ``switch`` on, hands out a new problem object each
    step with its own q (offset by 1 mrad): a log that kept the first problem's arrays would differ."""

    def __init__(self, switch: int) -> None:
        super().__init__(jit=False)
        self.switch, self.steps = switch, 0

    def step(self, terms, stack, q, dq, t):
        tau = super().step(terms, stack, q, dq, t)
        self.steps += 1
        if self.steps > self.switch:
            self.problem = dataclasses.replace(self.problem, q=self.problem.q + 1e-3)
        return tau

    def command(self, terms, stack, q, dq, t):  # the loop's call, through this step
        return self.step(terms, stack, q, dq, t) - self.problem.g


class Witness(SimulatedRobot):
    """Copies, quantity by quantity, what the controller's problem held at each step (read at the
    next read, before the next step) and each written command: the reference a log must equal."""

    def __init__(self, simulation, controller) -> None:
        super().__init__(simulation)
        self.controller, self.seen, self.commands = controller, [], []

    def read(self):
        if self.commands:
            p = self.controller.problem
            row = {"q": p.q.copy(), "dq": p.dq.copy(), "gravity": p.g.copy(), "t": p.t,
                   "status": self.controller.backend.status}
            for level in p.levels:
                for name, sl in zip(level.task_names, level.slices, strict=True):
                    row[f"error:{name}"] = level.rows.error[sl].copy()
                    row[f"error_rate:{name}"] = level.rows.error_rate[sl].copy()
            self.seen.append(row)
        return self.simulation.state()

    def write(self, command):
        self.commands.append(command.copy())
        self.simulation.step(command)


def _run(backend, path=None) -> tuple[dict, Witness, list]:
    controller, simulation = SCENARIO.build(backend)
    io = Witness(simulation, controller)
    log = RunLog(path=path)
    monitored = []
    record = log.record

    def record_and_watch(*args):
        record(*args)
        monitored.append(log.monitored()[0].copy())

    log.record = record_and_watch
    run_loop(controller, io, STEPS + 1, log, progress=False)  # the witness sees steps 0 … STEPS − 1
    return log.arrays(), io, monitored


@pytest.mark.parametrize(("name", "factory"), [
    ("numpy closed form", ClosedForm),
    ("compiled closed form", lambda: CompiledClosedForm(jit=False)),
    ("compiled QP", lambda: make_backend("qp-compiled-daqp", robot=SCENARIO.robot())),
    ("observer, predicted state", lambda: ObservedBackend(CompiledClosedForm(jit=False), delay_steps=1)),
    ("problem object changes", lambda: SwitchingProblem(switch=CHUNK // 2)),
])
def test_log_holds_each_step_s_problem(name, factory, tmp_path):
    """In memory and streamed: bit for bit the witness's copies, and the monitor's residual."""
    memory, io, monitored = _run(factory())
    streamed, _, _ = _run(factory(), tmp_path / "log.h5")
    assert memory.keys() == streamed.keys()
    for key in memory.keys() - {"compute_time"}:
        np.testing.assert_array_equal(memory[key], streamed[key], err_msg=f"{name}: {key}")
    for key in io.seen[0]:
        expected = np.array([row[key] for row in io.seen])
        np.testing.assert_array_equal(memory[key][:STEPS], expected, err_msg=f"{name}: {key}")
    np.testing.assert_array_equal(memory["tau"], np.array(io.commands), err_msg=name)
    np.testing.assert_array_equal(np.array(monitored), memory["error:rcm"], err_msg=name)
    np.testing.assert_array_equal(memory["rcm_residual"], memory["error:rcm"])
    assert np.all(np.isfinite(memory["constraint_acc_error"])) and np.all(np.isfinite(memory["p_tip"]))


@pytest.mark.parametrize("segment", [None, 700])  # the spectrum's: one over the whole log, or two (700, 1310 steps)
def test_blocks_of_a_file_are_the_whole_log(segment, tmp_path, monkeypatch):
    """Every metric over blocks of the file is the whole log's: exact, or to the round-off of sums in another order."""
    if segment is not None:
        monkeypatch.setattr(metrics, "SPECTRUM_SEGMENT", segment)
    controller, simulation = SCENARIO.build(CompiledClosedForm(jit=False))
    log = RunLog(path=tmp_path / "log.h5")
    run_loop(controller, SimulatedRobot(simulation), 2 * CHUNK + 10, log, progress=False)
    whole = read_log(tmp_path / "log.h5")
    blocks = list(iter_blocks(tmp_path / "log.h5", size=CHUNK // 3))
    assert len(blocks) == -(-(2 * CHUNK + 10) // (CHUNK // 3))
    np.testing.assert_array_equal(np.vstack([b["tau"] for b in blocks]), whole["tau"])
    one = summarize(whole, SCENARIO.dt, 1.0, "x", 0.5, controller.robot.limits)
    many = summarize(iter(blocks), SCENARIO.dt, 1.0, "x", 0.5, controller.robot.limits)
    assert many.keys() == one.keys()
    sums = {"tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_mean_abs_nm", "torque_mean_abs_per_joint_nm",
            "torque_sum_abs_nm", "torque_rate_mean_abs_nm_s", "control_step_median_us", "control_step_p99_us"}
    for key in one.keys() - sums:  # maxima, counts, the stop, the spectrum's share (the same segments)
        assert many[key] == one[key], key
    for key in sums:  # rows added one by one, the blocks' sums in another order: relative round-off < steps x eps
        np.testing.assert_allclose(many[key], one[key], rtol=(2 * CHUNK + 10) * np.finfo(float).eps, err_msg=key)
    assert 0 < one["torque_high_frequency_energy"] < 1


def test_a_stack_without_an_rcm_task_runs_through_loop_log_and_metrics(tmp_path):
    """Tip tracking and posture only: no RCM residual anywhere, the tip error is logged by name."""
    scenario = SpiralScenario(duration=1.0)
    robot = scenario.robot()
    stack = TaskStack([TipTracking(scenario.reference(robot), kp=1000.0, kd=2.0 * np.sqrt(1000.0)),
                       posture(robot, scenario.q0, 5.0, scenario.dt)])
    controller = Controller(robot, stack, ClosedForm())
    controller.reset(scenario.q0)
    simulation = Simulation(robot, scenario.trocar(robot), dt=scenario.dt)  # a trocar drawn, no tissue
    simulation.reset(scenario.q0)
    log = RunLog(path=tmp_path / "log.h5")
    run_loop(controller, SimulatedRobot(simulation), 500, log, progress=False)
    arrays = log.arrays()
    assert "rcm_residual" not in arrays and "trocar" not in arrays and str(arrays["tip_task"]) == "tip"
    metrics = summarize(arrays, scenario.dt, 1.0, "closed-form", 0.5, robot.limits)
    assert metrics["rcm_residual_max_abs_m"] is None and metrics["steps"] == 500
    assert 0 < metrics["tip_error_max_abs_m"] < 1e-3
    names = {p.name for p in plot_run(arrays, tmp_path)}
    assert names == {"tip_error.png", "torques.png", "overview.png"}


def test_worst_residual_is_the_largest_norm():
    residuals = [np.array([1e-4, 0.0]), np.array([0.0, 8e-3]), np.array([-5e-3, 5e-3])]
    np.testing.assert_array_equal(worst_residual(residuals), [0.0, 8e-3])
    np.testing.assert_array_equal(worst_residual(residuals[:1]), residuals[0])
    # a NaN residual (a second RCM task whose trocar signal turned NaN) is the worst, so the monitor stops on it
    np.testing.assert_array_equal(worst_residual([residuals[0], np.array([np.nan, 0.0])]), [np.nan, 0.0])
    assert TaskSpaceMonitor().check(worst_residual([residuals[0], np.array([np.nan, 0.0])]), None) is not None


def test_a_long_log_without_a_path_streams_to_a_temporary_file(monkeypatch):
    """Beyond SPILL_CHUNKS chunks the rows go to disk (memory stays bounded), with the same numbers."""
    import rcmqp.runtime.log as log_module

    def run():
        controller, simulation = SCENARIO.build(CompiledClosedForm(jit=False))
        log = RunLog()
        run_loop(controller, SimulatedRobot(simulation), 3 * CHUNK + 7, log, progress=False)
        return log

    kept = run()
    monkeypatch.setattr(log_module, "SPILL_CHUNKS", 2)
    spilled = run()
    assert kept.path is None and spilled.path is not None and spilled.path.exists() and not spilled._chunks
    a, b = kept.arrays(), spilled.arrays()
    for key in a.keys() - {"compute_time"}:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    path = spilled.path
    del spilled
    import gc

    gc.collect()
    assert not path.exists()  # the temporary file goes with the log


def test_log_npz_names_its_joints_and_the_unit_of_every_array(tmp_path):
    import json

    from rcmqp.cli.main import main

    assert main(["run", "spiral", "--duration", "1", "--tissue-stiffness", "0", "--out", str(tmp_path),
                 "--no-progress"]) in (0, 3)
    log = np.load(tmp_path / "log.npz")
    assert list(log["joint_names"]) == [f"panda_joint{i}" for i in range(1, 8)]
    units = json.loads(str(log["units"]))
    arrays = set(log) - {"units", "joint_names"}
    assert set(units) == arrays
    assert units["q"] == "rad" and units["tau"] == "N m" and units["t"] == "s" and units["tip_error"] == "m"
    assert all(units[key] for key in arrays), [key for key in arrays if not units[key]]


def test_a_log_stopped_before_its_first_step_keeps_the_stop(tmp_path):
    log = RunLog()
    log.note_stop("non-finite robot state", 0)
    log.close()
    saved = np.load(log.save(tmp_path / "log.npz"))
    assert len(saved["t"]) == 0 and str(saved["stop_reason"]) == "non-finite robot state" and saved["stop_step"] == 0


def test_a_long_stop_reason_is_cut_on_a_character_and_reads_back(tmp_path):
    """A reason (and a status name) of 3-byte characters beyond the file's 4096 (256) bytes: cut between characters,
    marked, readable."""
    from rcmqp.runtime.logfile import LogFile, log_info, open_log

    layout = [(n, ()) for n in ("t", "compute_time", "status")] + [(n, (1,)) for n in ("q", "dq", "tau", "gravity")]
    file = LogFile(tmp_path / "log.h5")
    file.start(layout, {"levels": [], "roles": {}})
    file.append(np.zeros((2, 7)), ["€" * 100])
    reason = "€" * 2000  # 6000 bytes: a cut at 4096 (or 4096 − the marker) bytes splits a character
    file.close(reason, 1)
    log = read_log(tmp_path / "log.h5")
    with open_log(tmp_path / "log.h5") as opened:
        stored = log_info(opened)[2]
    assert str(log["stop_reason"]) == stored and int(log["stop_step"]) == 1
    assert stored.endswith(" [truncated]") and len(stored.encode()) <= 4096
    kept = stored.removesuffix(" [truncated]")
    assert reason.startswith(kept) and len(kept.encode()) > 4096 - len(" [truncated]") - 3  # one character lost at most
    assert str(log["status"][0]) == "€" * 81 + " [truncated]"  # 243 + 12 bytes of 256
