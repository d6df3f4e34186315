"""Start a franka-sim server (libfranka's protocol, MuJoCo physics) on one loopback address, with a
given MJCF as its physics model, a given URDF served to the client and a given start pose held.

Runs in franka-sim's own environment (it needs franka_sim, not rcmqp): ``python
tests/franka_sim_launcher.py --mjcf arm.xml --urdf arm.urdf --q0 "$(cat q0.txt)"``. Stopped by
SIGTERM or SIGINT. Changes to franka-sim's server: the start pose replaces its fixed initial pose
(its idle hold, a joint position servo, holds it until a client takes over), the state reports
the base at rest under gravity (``O_ddP_O``), as the FR3 does, and its UDP socket is on --host too.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import signal
import socket
import sys
import types

GRAVITY = 9.81
"""[m/s²]: libfranka's Model.gravity takes the gravity vector from the state's O_ddP_O, which
franka-sim leaves at zero."""


def loopback_udp(host: str) -> types.SimpleNamespace:
    """The ``socket`` module with UDP sockets bound to ``host`` when made (the server's state and
    command socket would otherwise bind all interfaces on its first send)."""

    class BoundSocket(socket.socket):
        def __init__(self, family=socket.AF_INET, kind=socket.SOCK_STREAM, *args, **kwargs):
            super().__init__(family, kind, *args, **kwargs)
            if kind == socket.SOCK_DGRAM:
                self.bind((host, 0))

    return types.SimpleNamespace(**{**vars(socket), "socket": BoundSocket})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="loopback address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=1337, help="TCP command port (libfranka connects to 1337)")
    parser.add_argument("--mjcf", required=True, help="physics model (MJCF with joints named *joint1..*joint7)")
    parser.add_argument("--urdf", required=True, help="URDF served to the client (GetRobotModel)")
    parser.add_argument("--q0", required=True, help="start pose, 7 joint angles [rad] separated by spaces")
    parser.add_argument("--enforce-comm-constraints", action="store_true",
                        help="abort a motion after 20 consecutive lost command cycles, as the FCI does")
    parser.add_argument("--enforce-motion-limits", action="store_true",
                        help="abort a motion whose command breaks the FCI's limits, as the FCI does")
    args = parser.parse_args()
    if not ipaddress.ip_address(args.host).is_loopback:
        parser.error(f"--host {args.host} is not a loopback address")
    q0 = [float(v) for v in args.q0.split()]
    if len(q0) != 7:
        parser.error(f"--q0 needs 7 joint angles, got {len(q0)}")
    os.environ["FR3_MJCF"] = os.path.abspath(args.mjcf)  # no network fetch of franka-sim's own model
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from franka_sim import mujoco_franka_sim, robot_state
    from franka_sim.franka_sim_server import FrankaSimServer
    from franka_sim.server import state_stream

    mujoco_franka_sim.ARM_INITIAL_Q[:] = q0  # in place: every module holding the array sees it
    fresh_state = robot_state.RobotState.__init__

    def state_at_rest_under_gravity(self, *args, **kwargs):  # the FR3 reports its base's gravity vector
        fresh_state(self, *args, **kwargs)
        self.state["O_ddP_O"] = [0.0, 0.0, -GRAVITY]

    robot_state.RobotState.__init__ = state_at_rest_under_gravity
    state_stream.socket = loopback_udp(args.host)
    server = FrankaSimServer(host=args.host, port=args.port, urdf_path=os.path.abspath(args.urdf),
                             enable_gripper=False, physics="mujoco",
                             enforce_comm_constraints=args.enforce_comm_constraints,
                             enforce_motion_limits=args.enforce_motion_limits)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    try:
        server.start()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    sys.exit(0)


if __name__ == "__main__":
    main()
