"""rcmqp: torque-level, constraint-consistent control of surgical robots with an RCM constraint."""

from rcmqp.controller import Controller
from rcmqp.description import ToolSpec
from rcmqp.exceptions import FrameNotFoundError, InvalidInputError, RcmqpError
from rcmqp.limits import FR3_LIMITS, JointLimits
from rcmqp.robot import RobotModel
from rcmqp.solvers import ClosedForm
from rcmqp.stack import TaskStack
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking

__all__ = [
    "FR3_LIMITS",
    "RCM",
    "ClosedForm",
    "Controller",
    "FrameNotFoundError",
    "InvalidInputError",
    "JointLimits",
    "NullSpaceImpedance",
    "RcmqpError",
    "RobotModel",
    "TaskStack",
    "TipTracking",
    "ToolSpec",
]
__version__ = "0.1.0"
