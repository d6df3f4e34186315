"""Gain sets, their JSON files, and the insertion-depth gain schedule applied at every step (see docs/tuning.md)."""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.io import read_json, write_json
from rcmqp.solvers.base import Backend, BackendWrapper

GAINS_FORMAT = "rcmqp-gains"
SCHEDULE_FORMAT = "rcmqp-gain-schedule"
SCHEDULE_VARIABLES = ("alpha", "lever_ratio")
DEFAULT_SMOOTHING = 0.05
"""Time constant [s] of the filter between the scheduled and the applied gains."""
GAIN_RESOLUTION = 1e-4
"""The tasks' gains are replaced once the filtered ones moved this much (in log kp and ζ) since the last time."""


def _positive(value) -> bool:
    """Whether ``value`` is a positive finite number (not a bool)."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value) and value > 0


@dataclass(frozen=True)
class GainSet:
    """Task gains: kp_* stiffness (RCM, tip [N/m]; null space [N m/rad]), zeta_* damping ratios
    (kd = 2·ζ·√kp), observer_gain K_O [1/s] or None (no observer). Defaults: today's gains."""

    kp_rcm: float = 1500.0
    zeta_rcm: float = 1.0
    kp_tip: float = 1000.0
    zeta_tip: float = 1.0
    kp_null: float = 5.0
    zeta_null: float = 1.0
    observer_gain: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not _positive(value) and not (value is None and f.name == "observer_gain"):
                raise InvalidInputError(f"gain {f.name} must be a positive finite number, got {value!r}")

    def scenario_fields(self) -> dict[str, float]:
        """The gains as :class:`~rcmqp.app.scenarios.SpiralScenario` fields (without the observer)."""
        return {k: v for k, v in asdict(self).items() if k != "observer_gain"}

    @classmethod
    def from_dict(cls, data: dict, where: str = "gains") -> GainSet:
        """A gain set from a JSON object; every key must be known, missing ones take the defaults."""
        if not isinstance(data, dict):
            raise InvalidInputError(f"{where}: expected an object of gains, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInputError(f"{where}: unknown gain(s) {unknown}; known: {sorted(known)}")
        try:
            return cls(**data)
        except InvalidInputError as err:
            raise InvalidInputError(f"{where}: {err}") from None


PARAMETERS = ("kp_rcm", "zeta_rcm", "kp_tip", "zeta_tip", "kp_null", "zeta_null")
"""The gains a schedule interpolates per step, in :meth:`GainSchedule.vector` order."""
_LOG = np.array([name.startswith("kp") for name in PARAMETERS])


def lever_ratio(alpha: float | np.ndarray) -> float | np.ndarray:
    """Lever-arm ratio (1 − α)/α: shaft length outside the trocar over the length inside."""
    return (1.0 - alpha) / alpha


@dataclass(frozen=True)
class GainSchedule:
    """Gain sets at insertion factors ``alphas`` (increasing, in (0, 1)), interpolated in ``variable`` ("alpha" or
    "lever_ratio"; docs/tuning.md); one ``observer_gain`` [1/s] or None for the run (K_O must not jump)."""

    alphas: tuple[float, ...]
    gains: tuple[GainSet, ...]
    variable: str = "alpha"
    observer_gain: float | None = None

    def __post_init__(self) -> None:
        a = np.asarray(self.alphas, dtype=float)
        if a.ndim != 1 or a.size == 0 or len(self.gains) != a.size:
            raise InvalidInputError(f"gain schedule: need one gain set per α knot, got {a.size} knots and "
                                    f"{len(self.gains)} sets")
        if not np.all((a > 0) & (a < 1)) or np.any(np.diff(a) <= 0):
            raise InvalidInputError(f"gain schedule: α knots must be strictly increasing in (0, 1), got {a.tolist()}")
        if self.variable not in SCHEDULE_VARIABLES:
            raise InvalidInputError(f"gain schedule: variable must be one of {SCHEDULE_VARIABLES}, "
                                    f"got {self.variable!r}")
        if self.observer_gain is not None and not _positive(self.observer_gain):
            raise InvalidInputError(f"gain schedule: observer_gain must be positive, got {self.observer_gain}")
        values = np.array([[getattr(g, p) for p in PARAMETERS] for g in self.gains])
        values[:, _LOG] = np.log(values[:, _LOG])
        object.__setattr__(self, "_x", self._coordinate(a).tolist())
        object.__setattr__(self, "_values", values)

    def _coordinate(self, alpha: float | np.ndarray) -> float | np.ndarray:
        """The interpolation coordinate of α, increasing in α for either variable."""
        return alpha if self.variable == "alpha" else -lever_ratio(alpha)

    def vector(self, alpha: float) -> np.ndarray:
        """Interpolated [log kp_rcm, ζ_rcm, log kp_tip, ζ_tip, log kp_null, ζ_null] at α."""
        x, values = self._x, self._values
        if len(x) == 1:
            return values[0].copy()
        c = self._coordinate(min(max(alpha, self.alphas[0]), self.alphas[-1]))
        i = min(max(bisect.bisect_right(x, c) - 1, 0), len(x) - 2)
        w = (c - x[i]) / (x[i + 1] - x[i])
        return values[i] + w * (values[i + 1] - values[i])

    def at(self, alpha: float) -> GainSet:
        """The gain set at insertion factor α (with the schedule's observer gain)."""
        v = self.vector(alpha)
        v[_LOG] = np.exp(v[_LOG])
        return GainSet(**{p: float(x) for p, x in zip(PARAMETERS, v, strict=True)}, observer_gain=self.observer_gain)


# --- files ---------------------------------------------------------------------------------------


def _read(path: str | Path, expected: str) -> dict:
    data = read_json(path, "gain file")
    if not isinstance(data, dict) or data.get("format") != expected:
        found = data.get("format") if isinstance(data, dict) else None
        raise InvalidInputError(f"{path}: expected a {expected!r} file, found format {found!r}")
    return data


def save_gains(path: str | Path, gains: GainSet, **info) -> Path:
    """Write ``gains`` (and JSON-ready ``info``, e.g. how they were chosen) as a gain file."""
    write_json(path, {"format": GAINS_FORMAT, "version": 1, "gains": asdict(gains), **info})
    return Path(path)


def load_gains(path: str | Path) -> GainSet:
    """The gain set of a gain file (as written by :func:`save_gains` / ``rcmqp tune``)."""
    data = _read(path, GAINS_FORMAT)
    return GainSet.from_dict(data.get("gains"), f"{path}: gains")


def save_schedule(path: str | Path, schedule: GainSchedule, **info) -> Path:
    """Write ``schedule`` (and JSON-ready ``info``) as a gain-schedule file."""
    points = [{"alpha": float(a), "gains": asdict(g)} for a, g in zip(schedule.alphas, schedule.gains, strict=True)]
    write_json(path, {"format": SCHEDULE_FORMAT, "version": 1, "variable": schedule.variable,
               "observer_gain": schedule.observer_gain, "points": points, **info})
    return Path(path)


def load_schedule(path: str | Path) -> GainSchedule:
    """The schedule of a gain-schedule file (as written by :func:`save_schedule`)."""
    data = _read(path, SCHEDULE_FORMAT)
    points = data.get("points")
    if not isinstance(points, list) or not points:
        raise InvalidInputError(f"{path}: 'points' must be a non-empty list of {{alpha, gains}}")
    alphas, sets = [], []
    for i, point in enumerate(points):
        if not isinstance(point, dict) or "alpha" not in point or "gains" not in point:
            raise InvalidInputError(f"{path}: points[{i}] needs 'alpha' and 'gains'")
        alpha = point["alpha"]
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
            raise InvalidInputError(f"{path}: points[{i}].alpha must be a number in (0, 1), got {alpha!r}")
        alphas.append(float(alpha))
        sets.append(GainSet.from_dict(point["gains"], f"{path}: points[{i}].gains"))
    try:
        return GainSchedule(tuple(alphas), tuple(sets), data.get("variable", "alpha"), data.get("observer_gain"))
    except InvalidInputError as err:
        raise InvalidInputError(f"{path}: {err}") from None


# --- the schedule in the loop --------------------------------------------------------------------


class DepthScheduledGains(BackendWrapper):
    """Runs ``inner`` and sets the RCM, tip and null-space gains each step from ``schedule`` at the measured α = d / L,
    filtered with time constant ``smoothing`` [s]; ``alpha``, ``applied``: the last α and filtered gain vector."""

    def __init__(self, inner: Backend, schedule: GainSchedule, smoothing: float = DEFAULT_SMOOTHING) -> None:
        if not smoothing >= 0:
            raise InvalidInputError(f"gain schedule: smoothing must be >= 0 [s], got {smoothing}")
        super().__init__(inner, "schedule")
        self.schedule = schedule
        self.smoothing = float(smoothing)
        self.alpha = float("nan")
        self.applied: np.ndarray | None = None
        self._given: np.ndarray | None = None  # the vector last given to the tasks
        self._t = 0.0

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self._model = robot.model
        self._data = robot.model.createData()
        self._frame = robot.model.getFrameId(robot.ref_frame)
        self._length = robot.tool.length
        self._rcm, self._tip, self._null = (stack.task(n) for n in ("rcm", "tip", "nullspace"))

    def reset(self) -> None:
        super().reset()
        self.alpha = float("nan")
        self.applied = self._given = None

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        tau = self.inner.step(terms, stack, q, dq, t)
        self._schedule(q, t)
        return tau

    def solve(self, problem: Problem) -> np.ndarray:
        tau = self.inner.solve(problem)
        self._schedule(problem.q, problem.t)
        return tau

    def _schedule(self, q: np.ndarray, t: float) -> None:
        """Measure α = (L − trocar's distance along the shaft) / L at (q [rad], t [s]); set the filtered gains."""
        pin.forwardKinematics(self._model, self._data, q)
        placement = pin.updateFramePlacement(self._model, self._data, self._frame)
        along = float(placement.rotation[:, 2].dot(self._rcm.trocar_position(t) - placement.translation))
        self.alpha = (self._length - along) / self._length
        target = self.schedule.vector(self.alpha)
        if self.applied is None or self.smoothing == 0:
            self.applied = target
        else:
            dt = max(t - self._t, 0.0)
            self.applied = self.applied + dt / (self.smoothing + dt) * (target - self.applied)
        self._t = t
        if self._given is not None and float(np.max(np.abs(self.applied - self._given))) < GAIN_RESOLUTION:
            return
        self._given = self.applied
        v = np.where(_LOG, np.exp(self.applied), self.applied).tolist()  # kp_rcm, ζ_rcm, kp_tip, ζ_tip, kp_null, ζ_null
        for task, kp, zeta in zip((self._rcm, self._tip, self._null), v[::2], v[1::2], strict=True):
            task.set_gains(kp, 2.0 * zeta * math.sqrt(kp))
