"""How much a QP step may do: a work cap (iterations per stage; deterministic) or a wall-clock deadline per step."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property

from rcmqp.exceptions import InvalidInputError

ROBOT_DEADLINE = 0.8e-3
"""Default wall-clock deadline of a step on the robot [s]: the FR3's 1 ms period less room to send the command."""


@dataclass(frozen=True)
class Budget:
    """iterations: cap per stage (None: the solver's default); seconds: wall-clock deadline per step
    (None: none, the default; the results then never depend on the machine's load)."""

    iterations: int | None = None
    seconds: float | None = None

    def __post_init__(self) -> None:
        if self.iterations is not None and (isinstance(self.iterations, bool) or not isinstance(self.iterations, int)
                                            or self.iterations < 1):
            raise InvalidInputError(f"budget: iterations must be a positive integer, got {self.iterations!r}")
        if self.seconds is not None and not (isinstance(self.seconds, (int, float)) and math.isfinite(self.seconds)
                                             and self.seconds > 0):
            raise InvalidInputError(f"budget: the deadline must be a positive finite time [s], got {self.seconds!r}")

    @classmethod
    def wall_clock(cls, microseconds: float, option: str = "time budget") -> Budget:
        """A deadline of ``microseconds`` [µs] per step; a bad value raises naming ``option``."""
        if not (isinstance(microseconds, (int, float)) and math.isfinite(microseconds) and microseconds > 0):
            raise InvalidInputError(f"{option} must be a positive finite number of µs, got {microseconds!r}")
        return cls(seconds=microseconds * 1e-6)

    @property
    def deadline(self) -> bool:
        """True if the wall clock bounds a step (results then depend on the machine's speed and load)."""
        return self.seconds is not None

    def describe(self) -> str:
        """One line for a run's outputs, e.g. "work cap: 200 iterations per stage"."""
        cap = "the solver's own" if self.iterations is None else str(self.iterations)
        if self.deadline:
            return f"wall clock: {self.seconds * 1e6:.0f} µs per step (and at most {cap} iterations per stage)"
        return f"work cap: {cap} iterations per stage"

    def start(self) -> float:
        """When a step starting now must end [s, ``time.perf_counter``]; inf without a deadline (no clock read)."""
        return time.perf_counter() + self.seconds if self.deadline else math.inf

    def allowance(self, step_ends: float, last: bool) -> Allowance | None:
        """The next stage's allowance in the step ending at ``step_ends``: with a deadline a stage before the last
        may use half of the time left, the last all of it; None once the step's time is spent."""
        if not self.deadline:
            return self._untimed
        now = time.perf_counter()
        left = step_ends - now
        if left <= 0.0:
            return None
        seconds = left if last else 0.5 * left
        return Allowance(self.iterations, seconds, now + seconds)

    @cached_property
    def _untimed(self) -> Allowance:
        return Allowance(self.iterations)


@dataclass(frozen=True)
class Allowance:
    """What one stage may use: ``iterations`` (None: the solver's default) and, with a deadline,
    ``seconds`` until its end (inf without one)."""

    iterations: int | None
    seconds: float = math.inf
    ends_at: float = math.inf

    def expired(self) -> bool:
        """True once the stage's time is up (never without a deadline)."""
        return self.ends_at < math.inf and time.perf_counter() > self.ends_at
