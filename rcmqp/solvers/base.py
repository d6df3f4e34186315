"""The backend protocol (bind, attach, step, command, solve), the base of every wrapper, which forwards all of it
to its inner backend (docs/concepts.md, "One step, written once"), and the wrapper that clips the torque."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.model.terms import ModelTerms


@dataclass(frozen=True)
class Capabilities:
    """What a backend can solve: levels (the most row levels, None = any), inequality_rows (tasks'
    bounds), limits (keeps a JointLimits), compiled (the step runs as one compiled Function)."""

    levels: int | None = None
    inequality_rows: bool = False
    limits: bool = False
    compiled: bool = False


class Backend(ABC):
    """Maps a control step to joint torques [N m] (gravity included); ``problem`` is the last step's
    problem and ``status`` names its outcome ("ok", "damped:<level>", a QP's stage or fallback)."""

    name: str = "backend"
    status: str = "ok"
    capabilities: Capabilities = Capabilities()
    problem: Problem | None = None

    def bind(self, robot, stack) -> None:
        """Called once with the robot model and stack before the first step; raises
        :class:`~rcmqp.exceptions.InvalidInputError` for a stack this backend cannot solve."""
        caps = self.capabilities
        if caps.levels is not None and len(stack.levels) > caps.levels:
            raise InvalidInputError(f"{self.name}: solves at most {caps.levels} row levels, the stack has "
                                    f"{len(stack.levels)}: {[[t.name for t in lv] for lv in stack.levels]}")
        if not caps.inequality_rows:
            bounded = [t.name for t in stack.row_tasks if t.bound_size]
            if bounded:
                raise InvalidInputError(f"{self.name}: takes no inequality rows; task(s) {bounded} have bounds "
                                        "(use a QP backend)")

    def attach(self, terms: ModelTerms) -> None:  # noqa: B027 - optional hook
        """Called after :meth:`bind` with the model terms the steps use (a compiled backend builds its Function)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any state carried between steps (warm starts, previous torque, bases); see ``Controller.reset``."""

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """Joint torque [N m] at q [rad], q̇ [rad/s], t [s]: ``terms``, the stack's :attr:`problem`, :meth:`solve`."""
        terms.update(q, dq, t)
        self.problem = stack.evaluate(terms)
        return self.solve(self.problem)

    def command(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """τ − g [N m] of :meth:`step`: what a Franka arm takes (it compensates gravity itself)."""
        return self.step(terms, stack, q, dq, t) - self.problem.g

    def command_sent(self, command: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Told after each solve the command [N m, without gravity] the loop sent (after the safety layer)."""

    @abstractmethod
    def solve(self, problem: Problem) -> np.ndarray:
        """Joint torque for ``problem``."""


def find_backend(backend: Backend | None, wanted: Callable[[Backend], bool]) -> Backend | None:
    """The first of ``backend`` and the backends it wraps (outside in) that is ``wanted``, or None."""
    while backend is not None and not wanted(backend):
        backend = getattr(backend, "inner", None)
    return backend


class BackendWrapper(Backend):
    """A backend that changes what ``inner`` returns (:meth:`adjust`); everything else is forwarded."""

    def __init__(self, inner: Backend, suffix: str) -> None:
        self.inner = inner
        self.name = f"{inner.name}+{suffix}"

    @property
    def capabilities(self) -> Capabilities:  # type: ignore[override]
        return self.inner.capabilities

    @property
    def problem(self) -> Problem | None:  # type: ignore[override]
        return self.inner.problem

    @property
    def status(self) -> str:  # type: ignore[override]
        return self._status if self._status is not None else self.inner.status

    _status: str | None = None

    def bind(self, robot, stack) -> None:
        self.inner.bind(robot, stack)

    def attach(self, terms: ModelTerms) -> None:
        self.inner.attach(terms)

    def reset(self) -> None:
        self.inner.reset()

    def command_sent(self, command: np.ndarray) -> None:
        self.inner.command_sent(command)

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self.adjust(self.inner.step(terms, stack, q, dq, t), terms)

    def solve(self, problem: Problem) -> np.ndarray:
        return self.adjust(self.inner.solve(problem), None)

    def adjust(self, tau: np.ndarray, terms: ModelTerms | None) -> np.ndarray:
        """The wrapper's change of the inner torque [N m]; sets ``_status`` (None: the inner's)."""
        return tau


class Clipped(BackendWrapper):
    """Runs ``inner`` and clips each joint torque (gravity included) to ±tau_max [N m]; status "clipped" if changed."""

    def __init__(self, inner: Backend, tau_max: np.ndarray) -> None:
        super().__init__(inner, "clip")
        self.tau_max = np.asarray(tau_max, dtype=float)

    def bind(self, robot, stack) -> None:
        if self.tau_max.shape != (robot.n,):  # np.clip would broadcast e.g. one value to every joint
            raise InvalidInputError(f"{self.name}: tau_max has shape {self.tau_max.shape}, the robot {robot.n} joints")
        if not np.all((self.tau_max > 0) & (self.tau_max < np.inf)):  # np.clip gave NaN, or −tau_max for negatives
            raise InvalidInputError(f"{self.name}: tau_max must be positive and finite [N m], got {self.tau_max}")
        super().bind(robot, stack)

    def adjust(self, tau: np.ndarray, terms: ModelTerms | None) -> np.ndarray:
        clipped = np.clip(tau, -self.tau_max, self.tau_max)
        self._status = "clipped" if np.any(clipped != tau) else None
        return clipped
