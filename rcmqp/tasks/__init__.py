"""Tasks of a stack: each emits its rows (or torque) from the shared per-step model terms."""

from rcmqp.tasks.base import RowTask, Task, TaskRows
from rcmqp.tasks.nullspace import NullSpaceImpedance
from rcmqp.tasks.rcm import RCM
from rcmqp.tasks.tip import TipTracking

__all__ = ["RCM", "NullSpaceImpedance", "RowTask", "Task", "TaskRows", "TipTracking"]
