"""The control loop at the robot boundary: read state, compute torque, write command.

The same loop drives the MuJoCo simulation and (through an adapter) the real arm. Commands
exclude gravity, as the FR3 takes them.
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np
from tqdm import tqdm

from rcmqp.controller import Controller
from rcmqp.log import RunLog
from rcmqp.sim.simulation import Simulation


class RobotIO(Protocol):
    """State in, torque out. ``dt`` is the control period [s]."""

    dt: float

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Joint positions [rad], velocities [rad/s], time [s]."""

    def write(self, command: np.ndarray) -> None:
        """Send joint torques [N m] without gravity."""


class SimulatedRobot:
    """:class:`RobotIO` of a :class:`~rcmqp.sim.simulation.Simulation`: one write is one step."""

    def __init__(self, simulation: Simulation) -> None:
        self.simulation = simulation
        self.dt = simulation.dt

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.simulation.state()

    def write(self, command: np.ndarray) -> None:
        self.simulation.step(command)


def run_loop(controller: Controller, io: RobotIO, steps: int, log: RunLog, progress: bool = True) -> RunLog:
    """Run ``steps`` control periods; every step is recorded in ``log`` (with its compute time)."""
    bar = tqdm(total=steps, disable=not progress, unit="step", mininterval=0.5, desc="control loop")
    for k in range(steps):
        q, dq, t = io.read()
        start = time.perf_counter()
        tau = controller(q, dq, t)
        command = controller.torque_without_gravity(tau)
        elapsed = time.perf_counter() - start
        io.write(command)
        log.record(k, controller, command, elapsed, io)
        bar.update(1)
    bar.close()
    return log
