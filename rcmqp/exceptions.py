"""One error tree for rcmqp: every bad input raises a subclass of :class:`RcmqpError`."""


class RcmqpError(Exception):
    """Base class of all rcmqp errors."""


class InvalidInputError(RcmqpError, ValueError):
    """A parameter, array shape or gain is not acceptable; the message names it."""


class FrameNotFoundError(InvalidInputError):
    """A frame or link name does not exist in the robot model."""

    def __init__(self, name: str, available: list[str], what: str = "frame") -> None:
        self.name = name
        self.available = list(available)
        super().__init__(f"unknown {what} {name!r}; the model has: {', '.join(self.available)}")


class TrocarNotOnShaftError(InvalidInputError):
    """The trocar is too far from the tool shaft at the start of a run."""


class DisplayError(RcmqpError):
    """No display for the live viewer, or no OpenGL context for offscreen video; the message says
    what to install or set."""


class SimulationUnstableError(RcmqpError):
    """MuJoCo found NaN, inf or huge values in the state at simulation step ``step`` (0-based)."""

    def __init__(self, step: int, detail: str) -> None:
        self.step = step
        self.reason = f"simulation unstable at step {step} ({detail})"
        super().__init__(self.reason)
