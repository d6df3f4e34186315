"""A franka-sim server for the tests: libfranka's own protocol on a loopback address, rcmqp's arm
and tool as its physics model and as the URDF it serves, the arm at rest at the start pose.

franka-sim pins numpy 1.26 and mujoco < 3.3, so it lives in an environment of its own: the Python
of ``$RCMQP_FRANKA_SIM_PYTHON``, else ``.franka-sim-venv/`` at the repository root (``.ci/run``
makes it), else this interpreter if it can import franka_sim. Without one, or without
pylibfranka here, the tests skip with the reason.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from rcmqp.model.robot import RobotModel
from rcmqp.sim.export import FR3_SIM_JOINTS, write_mjcf, write_urdf
from rcmqp.sim.scene import JointRealism

REPO = Path(__file__).resolve().parent.parent
LAUNCHER = Path(__file__).with_name("franka_sim_launcher.py")
FCI_PORT = 1337
"""libfranka connects to this TCP port; servers side by side differ in their loopback address."""
READY_LINE = "Starting MuJoCo simulation loop"
START_TIMEOUT = 60.0
"""[s] for the server to compile its model and start its physics loop."""
STOP_TIMEOUT = 10.0
"""[s] for the server to end after SIGTERM before its process group is killed."""
SUMMARY: list[str] = []
"""Lines the tests report (rates, errors, outcomes); printed at the end of the pytest run."""


def server_python() -> tuple[str | None, str]:
    """(an interpreter that can run franka-sim, None if there is none; why not)."""
    given = os.environ.get("RCMQP_FRANKA_SIM_PYTHON")
    if given:
        return (given, "") if Path(given).exists() else (None, f"$RCMQP_FRANKA_SIM_PYTHON={given} does not exist")
    venv = REPO / ".franka-sim-venv" / "bin" / "python"
    if venv.exists():
        return str(venv), ""
    if importlib.util.find_spec("franka_sim") is not None:
        return sys.executable, ""
    return None, "franka-sim is not installed (.ci/run puts it in .franka-sim-venv/)"


def free_loopback_host(port: int = FCI_PORT, candidates: int = 64) -> str:
    """The first of 127.0.0.1, 127.0.0.2, ... on which nothing listens on ``port``."""
    for i in range(1, candidates + 1):
        host = f"127.0.0.{i}"
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((host, port))
            except OSError:
                continue
        return host
    raise RuntimeError(f"no free loopback address for port {port} among 127.0.0.1-{candidates}")


@dataclass
class SimServer:
    """A running server process (its own process group) on ``host``; its output goes to ``log_path``."""

    host: str
    process: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the server's process group (if it still runs)."""
        if self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signum)
            except ProcessLookupError:
                pass

    def stop(self) -> None:
        """SIGTERM, then SIGKILL of the process group after :data:`STOP_TIMEOUT`."""
        self.signal(signal.SIGTERM)
        try:
            self.process.wait(STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.process.wait(STOP_TIMEOUT)


def start_server(robot: RobotModel, q0: np.ndarray, folder: Path, realism: JointRealism | None = FR3_SIM_JOINTS,
                 enforce_comm_constraints: bool = False, enforce_motion_limits: bool = False) -> SimServer:
    """Write ``robot`` as MJCF (joints with ``realism``) and URDF into ``folder`` and start a server
    holding ``q0`` [rad]; returns once its physics runs. Skips the test if it cannot start."""
    python, why = server_python()
    if python is None:
        pytest.skip(why)
    if importlib.util.find_spec("pylibfranka") is None:
        pytest.skip("pylibfranka is not installed")
    folder.mkdir(parents=True, exist_ok=True)
    mjcf, urdf = write_mjcf(robot, folder / "arm.xml", realism), write_urdf(robot, folder / "arm.urdf")
    host = free_loopback_host()
    command = [python, str(LAUNCHER), "--host", host, "--mjcf", str(mjcf), "--urdf", str(urdf),
               "--q0", " ".join(repr(float(v)) for v in q0)]
    command += ["--enforce-comm-constraints"] * enforce_comm_constraints
    command += ["--enforce-motion-limits"] * enforce_motion_limits
    log_path = folder / "server.log"
    with log_path.open("w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True)
    server = SimServer(host, process, log_path)
    deadline = time.monotonic() + START_TIMEOUT
    while READY_LINE not in server.log():
        if process.poll() is not None or time.monotonic() > deadline:
            server.stop()
            pytest.skip(f"the franka-sim server did not start: {server.log()[-2000:]}")
        time.sleep(0.05)
    return server
