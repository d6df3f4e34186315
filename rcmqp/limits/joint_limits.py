"""The limits of an arm in one object (joint position, velocity, torque, torque rate), with the FR3 preset."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rcmqp.exceptions import InvalidInputError

ENTRIES = ("q_min", "q_max", "dq_max", "tau_max", "tau_rate_max")
"""The per-joint entries of :class:`JointLimits`, in order."""


def per_joint(owner: str, which: str, value, n: int | None = None, positive: bool = True) -> np.ndarray:
    """A validated per-joint (or per-row) float array (a scalar is broadcast when ``n`` is given)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1 or (n is not None and arr.shape != (n,)):
        raise InvalidInputError(f"{owner}: {which} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        raise InvalidInputError(f"{owner}: {which} must be {'positive and ' if positive else ''}finite, got {value}")
    return arr


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, each None where not limited: q_min, q_max [rad] (a QP keeps ``margin`` [rad] inside them),
    dq_max [rad/s], tau_max [N m] on τ (symmetric), tau_rate_max [N m/s] on the command τ − g."""

    q_min: np.ndarray | None = None
    q_max: np.ndarray | None = None
    dq_max: np.ndarray | None = None
    tau_max: np.ndarray | None = None
    tau_rate_max: np.ndarray | None = None
    margin: float = 0.0

    def __post_init__(self) -> None:
        if (self.q_min is None) != (self.q_max is None):
            raise InvalidInputError("JointLimits: give q_min and q_max together (or neither)")
        given = [name for name in ENTRIES if getattr(self, name) is not None]
        n = np.size(getattr(self, given[0])) if given else 0
        for name in given:
            value = np.array(getattr(self, name), dtype=float)  # its own read-only copy: it stays as validated
            value.flags.writeable = False
            if value.ndim != 1:
                raise InvalidInputError(f"JointLimits.{name} must be a 1-D array, one value per joint, got shape "
                                        f"{value.shape}")
            if value.shape != (n,):
                raise InvalidInputError(f"JointLimits.{name} must have shape ({n},), got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise InvalidInputError(f"JointLimits.{name} must be finite on every joint, got {value}")
            if name not in ("q_min", "q_max") and np.any(value <= 0):
                raise InvalidInputError(f"JointLimits.{name} must be positive on every joint, got {value}")
            object.__setattr__(self, name, value)
        if self.q_min is not None and np.any(self.q_min >= self.q_max):
            raise InvalidInputError("JointLimits: q_min must be below q_max on every joint")
        if self.margin != 0 and self.q_min is None:  # it would be ignored
            raise InvalidInputError(f"JointLimits: a margin ({self.margin} rad) needs q_min and q_max")
        if not self.margin >= 0 or (self.q_min is not None and np.any(self.q_min + 2 * self.margin >= self.q_max)):
            raise InvalidInputError(f"JointLimits: margin must be ≥ 0 and keep q_min + 2·margin < q_max on every "
                                    f"joint, got {self.margin} rad")
        object.__setattr__(self, "margin", float(self.margin))

    def __eq__(self, other: object) -> bool:
        """Equal entries (None where either is None) and margin."""
        if not isinstance(other, JointLimits):
            return NotImplemented
        return self.margin == other.margin and all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in ((getattr(self, name), getattr(other, name)) for name in ENTRIES))

    def __hash__(self) -> int:
        return hash((self.margin, self.n, tuple(getattr(self, name) is None for name in ENTRIES)))

    @property
    def n(self) -> int:
        """The number of joints (0 if nothing is limited)."""
        return next((len(getattr(self, name)) for name in ENTRIES if getattr(self, name) is not None), 0)

    @property
    def has_motion_limits(self) -> bool:
        """Whether the joint position or velocity is limited."""
        return self.q_min is not None or self.dq_max is not None

    def complete(self, owner: str, entries: tuple[str, ...] = ENTRIES) -> JointLimits:
        """These limits, checked to give each of ``entries`` (``owner``, who needs them, names the error)."""
        missing = [name for name in entries if getattr(self, name) is None]
        if missing:
            raise InvalidInputError(f"{owner} needs these JointLimits entries; missing {', '.join(missing)}")
        return self

    def scaled_torque(self, factor: float) -> JointLimits:
        """The same limits with tau_max multiplied by ``factor`` (> 0)."""
        if not factor > 0:
            raise InvalidInputError(f"torque limit scale must be positive, got {factor}")
        if self.tau_max is None:
            raise InvalidInputError("torque limit scale: these limits have no tau_max")
        return replace(self, tau_max=self.tau_max * factor)


def checked(limits, n: int) -> JointLimits:
    """``limits``, checked to be a :class:`JointLimits` for a robot with ``n`` joints (no limit at all fits any)."""
    if not isinstance(limits, JointLimits):
        raise InvalidInputError(f"limits must be a rcmqp.limits.JointLimits, got {limits!r}")
    if limits.n not in (0, n):
        raise InvalidInputError(f"JointLimits: limits for {limits.n} joints, the robot has {n}")
    return limits


def chosen(own: JointLimits | None, stack, robot) -> JointLimits:
    """A backend's limits: its ``own``, else the ``stack``'s, else the ``robot``'s, checked against its joints."""
    stack_limits = getattr(stack, "limits", None)
    return checked(own if own is not None else stack_limits if stack_limits is not None else robot.limits, robot.n)


FR3_LIMITS = JointLimits(
    q_min=np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    q_max=np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    dq_max=np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    tau_max=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
    tau_rate_max=np.full(7, 1000.0),
)
"""Franka Research 3 limits (Franka's published control parameters)."""
