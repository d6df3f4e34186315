"""A task of your own: keep the elbow on a plane, as a third priority level.

Run it with ``python docs/examples/custom_task.py``. It simulates the paper's spiral (5 s) in
MuJoCo with the stack [RCM, tip, elbow on a plane, posture] and prints how well each level is met.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rcmqp import RCM, Controller, InvalidInputError, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.sim.simulation import Simulation
from rcmqp.tasks import RowTask, TaskRows
from rcmqp.tasks.base import Parameter, gains, pack_parameters, pd_force


class FrameOnPlane(RowTask):
    """Holds a frame's origin p on the plane nᵀp = d: one row, e = nᵀp − d [m].

    normal: the plane's unit normal n (world axes); offset: d [m]; kp [N/m], kd [N s/m]
    (default 2·sqrt(kp)).
    """

    size = 1  # one equality row
    kp = Parameter()  # parts of the task's parameter vector: set_gains or `task.kp = …` writes into it
    kd = Parameter()
    plane = Parameter()

    def __init__(self, frame: str, normal, offset: float, kp: float = 200.0, kd: float | None = None,
                 name: str = "plane") -> None:
        normal = np.asarray(normal, dtype=float)
        if normal.shape != (3,) or not np.isclose(np.linalg.norm(normal), 1.0):
            raise InvalidInputError(f"{name}: normal must be a unit 3-vector, got {normal}")
        self.name = name
        self.frames = (frame,)  # the frames rows() reads, in order
        kp, kd = gains(name, kp, kd, self.size)  # validated; kd = 2·sqrt(kp) by default
        # gains first, then what else rows() needs, in one vector that every backend reads each step
        pack_parameters(self, kp=kp, kd=kd, plane=np.concatenate([normal, [float(offset)]]))

    def rows(self, ops, frames, q, dq, signal, params) -> TaskRows:
        frame = frames[0]  # position, rotation, jacobian (6×n, linear rows first), velocity, drift
        kp, kd = params[0:1], params[1:2]
        n_t, d = ops.row(params[2:5]), params[5:6]  # nᵀ as a 1×3 matrix, the offset
        error = n_t @ frame.position - d  # nᵀp − d [m]
        error_rate = n_t @ frame.velocity[:3]  # nᵀṗ (the plane does not move)
        return TaskRows(
            jacobian=n_t @ frame.jacobian[:3, :],  # d/dt (nᵀp) = nᵀ J_p q̇
            bias=n_t @ frame.drift[:3],  # d²/dt² (nᵀp) = nᵀ J_p q̈ + nᵀ drift_p
            acc_ff=ops.zeros(1),
            pd_force=pd_force(kp, kd, error, error_rate),
            error=error,
            error_rate=error_rate,
        )


def main(duration: float = 5.0) -> dict[str, float]:
    """Simulate the spiral while the elbow moves 2 cm sideways, onto the plane y = 0.02 m, and
    stays there; return the mean absolute errors [m] of the three levels."""
    scenario = SpiralScenario(duration=duration)
    robot = RobotModel.panda()
    elbow = FrameOnPlane("panda_link4", normal=[0.0, 1.0, 0.0], offset=0.02, kp=100.0, name="elbow_plane")
    stack = TaskStack([
        RCM(scenario.trocar(robot), kp=1500.0),  # level 1: the trocar stays on the shaft
        TipTracking(scenario.reference(robot), kp=1000.0),  # level 2: the tip follows the spiral
        elbow,  # level 3: your task, in what levels 1 and 2 leave free
        NullSpaceImpedance(kp=5.0),  # what is left: posture
    ])
    controller = Controller(robot, stack)  # the closed-form law, for any number of levels
    controller.reset(scenario.q0)
    simulation = Simulation(robot, scenario.trocar(robot), dt=scenario.dt)
    simulation.reset(scenario.q0)
    log = RunLog()
    run_loop(controller, SimulatedRobot(simulation), scenario.steps, log, progress=False)
    arrays = log.arrays()
    offsets = _frame_y(robot, "panda_link4", arrays["q"]) - 0.02
    late = len(offsets) // 2  # the second half, once the elbow has arrived
    return {
        "rcm_residual_mean_abs_m": float(np.abs(arrays["rcm_residual"]).mean()),
        "tip_error_mean_abs_m": float(np.abs(arrays["tip_error"]).mean()),
        "elbow_off_plane_start_m": float(abs(offsets[0])),
        "elbow_off_plane_late_mean_abs_m": float(np.abs(offsets[late:]).mean()),
    }


def _frame_y(robot: RobotModel, frame: str, qs: np.ndarray) -> np.ndarray:
    """y [m] of a frame's origin at each configuration of ``qs`` (pinocchio forward kinematics)."""
    data, frame_id = robot.model.createData(), robot.frame_id(frame)
    out = np.empty(len(qs))
    for k, q in enumerate(qs):
        pin.framesForwardKinematics(robot.model, data, q)
        out[k] = data.oMf[frame_id].translation[1]
    return out


def report(result: dict[str, float]) -> str:
    """The result as lines of name and value in mm (the keys end in _m: the values are in m)."""
    return "\n".join(f"{key.removesuffix('_m'):36s} {value * 1e3:9.4f} mm" for key, value in result.items())


if __name__ == "__main__":
    print(report(main()))
