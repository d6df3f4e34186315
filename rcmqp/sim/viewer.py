"""The run live in MuJoCo's passive viewer, paced to the wall clock: the simulation's drawn scene, a separate
model its state is copied to at each refresh (the simulated model stays bare; the mouse cannot push it)."""

from __future__ import annotations

import os
import sys
import time

import mujoco
import numpy as np

from rcmqp.exceptions import DisplayError
from rcmqp.sim.render import REFERENCE_MARKER_RGBA, add_marker
from rcmqp.sim.simulation import Simulation
from rcmqp.tasks.rcm import PointTrajectory

VIEWER_FPS = 60
"""Viewer refreshes per second of simulated time."""


class DrawnMirror:
    """The drawn scene of ``simulation`` (``model``, ``data``), showing its state as of the last
    :meth:`update`."""

    def __init__(self, simulation: Simulation) -> None:
        self.simulation = simulation
        self.model = simulation.drawn_model()
        self.data = mujoco.MjData(self.model)
        self.update()

    def update(self) -> None:
        """Copy the simulated state (joints, trocar bodies, time) and place everything drawn."""
        source, data = self.simulation.data, self.data
        data.qpos[:] = source.qpos
        data.qvel[:] = source.qvel
        data.mocap_pos[:] = source.mocap_pos
        data.mocap_quat[:] = source.mocap_quat
        data.time = source.time
        mujoco.mj_forward(self.model, data)


class ViewedRobot:
    """Wraps ``io`` (its steps advance ``simulation``): every 1/:data:`VIEWER_FPS` s simulated, refresh the viewer
    and wait for the wall clock (``realtime``); closing the window lets the run finish. A context manager."""

    def __init__(self, io, simulation: Simulation, reference: PointTrajectory | None = None,
                 realtime: bool = True) -> None:
        self.io = io
        self.dt = io.dt
        self.simulation = simulation
        self.reference = reference
        self.realtime = realtime
        self._every = max(1, round(1.0 / (VIEWER_FPS * io.dt)))
        self._writes = 0
        self._viewer = None
        self._start = 0.0
        self._mirror: DrawnMirror | None = None

    def __getattr__(self, name: str):  # read and the optional RobotIO parts (finish, gravity) of the wrapped io
        if name == "io":
            raise AttributeError(name)
        return getattr(self.io, name)

    def __enter__(self) -> ViewedRobot:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise DisplayError("--viewer needs a display (DISPLAY and WAYLAND_DISPLAY are unset); run it in a desktop "
                               "session, or record the run headless with --video FILE.mp4")
        import mujoco.viewer

        mirror = self._mirror = DrawnMirror(self.simulation)
        try:
            self._viewer = mujoco.viewer.launch_passive(mirror.model, mirror.data, show_left_ui=False)
        except Exception as err:  # GLFW reports a missing or refused display in several ways
            raise DisplayError(f"cannot open MuJoCo's viewer: {err}") from err
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def write(self, command: np.ndarray) -> None:
        self.io.write(command)
        self._writes += 1
        viewer = self._viewer
        if viewer is None or self._writes % self._every or not viewer.is_running():
            return
        with viewer.lock():
            self._mirror.update()
            viewer.user_scn.ngeom = 0
            if self.reference is not None:
                add_marker(viewer.user_scn, self.reference(self.simulation.time)[0], REFERENCE_MARKER_RGBA)
        viewer.sync()
        if self.realtime:
            lag = self.simulation.time - (time.perf_counter() - self._start)
            if lag > 0:
                time.sleep(lag)
