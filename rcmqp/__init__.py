"""rcmqp: torque-level, constraint-consistent control of surgical robots with an RCM constraint."""

from rcmqp.exceptions import FrameNotFoundError, InvalidInputError, RcmqpError
from rcmqp.formulation.stack import TaskStack
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits
from rcmqp.model.description import ToolSpec
from rcmqp.model.robot import RobotModel
from rcmqp.runtime.controller import Controller
from rcmqp.solvers import ClosedForm
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking

__all__ = ["FR3_LIMITS", "RCM", "ClosedForm", "Controller", "FrameNotFoundError", "InvalidInputError", "JointLimits",
           "NullSpaceImpedance", "RcmqpError", "RobotModel", "TaskStack", "TipTracking", "ToolSpec"]
__version__ = "0.1.0"
