"""Tasks of a stack: each emits its rows (equalities, bounds or both) from the shared per-step model terms."""

from rcmqp.tasks.base import BoundRows, RowTask, Task, TaskRows
from rcmqp.tasks.depth import InsertionDepth
from rcmqp.tasks.nullspace import NullSpaceImpedance
from rcmqp.tasks.orientation import AxisAlignment
from rcmqp.tasks.rcm import RCM
from rcmqp.tasks.tip import FramePosition, TipTracking
from rcmqp.tasks.workspace import WorkspaceBox

__all__ = [
    "RCM",
    "AxisAlignment",
    "BoundRows",
    "FramePosition",
    "InsertionDepth",
    "NullSpaceImpedance",
    "RowTask",
    "Task",
    "TaskRows",
    "TipTracking",
    "WorkspaceBox",
]
